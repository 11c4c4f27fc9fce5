"""A scene written as a user writes one (none of this project's ``<default>`` parameters), for the tests
of the report's emitter swap, film scaling and depth."""

import os
import pathlib
import shutil

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

OWN_SCENE = """<scene version="3.0.0">
    <default name="w" value="200"/>
    <sensor type="perspective">
        <film type="hdrfilm"><integer name="width" value="$w"/><integer name="height" value="100"/></film>
    </sensor>
    <emitter type="envmap" id="sky">
        <string name="filename" value="sky.exr"/>
        <float name="scale" value="1.5"/>
        <transform name="to_world"><rotate y="1" angle="40"/></transform>
        <float name="sampling_weight" value="2"/>
        <boolean name="mis_compensation" value="true"/>
    </emitter>
    <shape type="sphere"/>
</scene>"""


def write_own_scene(folder, map_name: str):
    """``OWN_SCENE`` made renderable in ``folder/own.xml`` (a diffuse sphere seen from the front, Mitsuba's
    ``path`` of max_depth 3), with the generated map ``map_name`` copied beside it as ``sky.exr``."""
    shutil.copy(os.path.join(ROOT, "scenes", "maps", f"{map_name}.exr"), os.path.join(folder, "sky.exr"))
    path = pathlib.Path(folder) / "own.xml"
    with open(path, "w") as f:
        f.write(OWN_SCENE.replace('<shape type="sphere"/>', '<shape type="sphere"><bsdf type="diffuse"/></shape>'
                                  '<integrator type="path"><integer name="max_depth" value="3"/></integrator>')
                .replace('<sensor type="perspective">', '<sensor type="perspective"><transform name="to_world">'
                         '<lookat origin="0, 0, 4" target="0, 0, 0" up="0, 1, 0"/></transform>'))
    return path
