<!-- Held out: no default, test or setting of this project was tuned on this scene. Rough conductors
     (alpha 0.05, 0.12, 0.3) and a rough plastic on a diffuse floor, seen from above at an angle.

     Parameters: as scenes/main.xml (emitter, envmap, scale, method, spp, res, max_depth); envmap is
     relative to this file (default: the studio map, ../maps/studio.exr). -->
<scene version="3.0.0">
    <default name="emitter" value="sh_envmap"/>
    <default name="envmap" value="../maps/studio.exr"/>
    <default name="scale" value="1"/>
    <default name="spp" value="64"/>
    <default name="res" value="256"/>
    <default name="max_depth" value="8"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="35"/>
        <transform name="to_world">
            <lookat origin="-2.5, 3.0, 4.2" target="0.1, 0.35, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
        </film>
    </sensor>

    <include filename="../emitters/$emitter.xml"/>

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="5"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.35, 0.35, 0.38"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="copper">
        <point name="center" x="-1.0" y="0.45" z="0.2"/>
        <float name="radius" value="0.45"/>
        <bsdf type="roughconductor">
            <string name="material" value="Cu"/>
            <float name="alpha" value="0.05"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="aluminium">
        <point name="center" x="0.1" y="0.45" z="-0.5"/>
        <float name="radius" value="0.45"/>
        <bsdf type="roughconductor">
            <string name="material" value="Al"/>
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.12"/>
        </bsdf>
    </shape>

    <shape type="cube" id="gold_box">
        <transform name="to_world">
            <scale value="0.32"/>
            <rotate y="1" angle="-25"/>
            <translate x="1.1" y="0.32" z="0.4"/>
        </transform>
        <bsdf type="roughconductor">
            <string name="material" value="Au"/>
            <float name="alpha" value="0.3"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="plastic">
        <point name="center" x="0.2" y="0.3" z="1.0"/>
        <float name="radius" value="0.3"/>
        <bsdf type="roughplastic">
            <rgb name="diffuse_reflectance" value="0.1, 0.3, 0.7"/>
            <float name="alpha" value="0.15"/>
        </bsdf>
    </shape>
</scene>
