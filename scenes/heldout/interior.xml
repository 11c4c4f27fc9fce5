<!-- Held out: no default, test or setting of this project was tuned on this scene (written in the
     eleventh session to check sh_path where the environment is mostly hidden). A closed room lit only
     through one window: most light samples toward the map from inside hit a wall, and much of the light
     arrives after a bounce. A diffuse floor and walls, a rough conductor sphere and a rough plastic
     block, seen from inside.

     Parameters: as scenes/main.xml (emitter, envmap, scale, method, spp, res, max_depth); envmap is
     relative to this file (default: the generated studio map, ../maps/studio.exr). -->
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
        <float name="fov" value="60"/>
        <transform name="to_world">
            <lookat origin="-1.6, 1.3, 1.6" target="0.6, 0.5, -0.6" up="0, 1, 0"/>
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

    <!-- The room: 4 x 2.5 x 4, centred on the origin in x and z, floor at y = 0. Every surface faces
         inward (rectangles are two-sided for diffuse BSDFs in Mitsuba only through twosided, so the
         walls are placed to face the room). -->
    <bsdf type="twosided" id="wall">
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.7, 0.68, 0.64"/>
        </bsdf>
    </bsdf>

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="2"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.4, 0.33, 0.25"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="ceiling">
        <transform name="to_world">
            <scale value="2"/>
            <rotate x="1" angle="90"/>
            <translate y="2.5"/>
        </transform>
        <ref id="wall"/>
    </shape>

    <shape type="rectangle" id="back_wall">
        <transform name="to_world">
            <scale x="2" y="1.25" z="1"/>
            <translate y="1.25" z="-2"/>
        </transform>
        <ref id="wall"/>
    </shape>

    <shape type="rectangle" id="front_wall">
        <transform name="to_world">
            <scale x="2" y="1.25" z="1"/>
            <rotate y="1" angle="180"/>
            <translate y="1.25" z="2"/>
        </transform>
        <ref id="wall"/>
    </shape>

    <shape type="rectangle" id="left_wall">
        <transform name="to_world">
            <scale x="2" y="1.25" z="1"/>
            <rotate y="1" angle="90"/>
            <translate x="-2" y="1.25"/>
        </transform>
        <ref id="wall"/>
    </shape>

    <!-- The right wall (x = 2) with a window 1.6 wide (z in [-1.2, 0.4]) and 1.2 high (y in [0.8, 2.0]):
         four panels around the opening. -->
    <shape type="rectangle" id="right_below">
        <transform name="to_world">
            <scale x="2" y="0.4" z="1"/>
            <rotate y="1" angle="-90"/>
            <translate x="2" y="0.4"/>
        </transform>
        <ref id="wall"/>
    </shape>
    <shape type="rectangle" id="right_above">
        <transform name="to_world">
            <scale x="2" y="0.25" z="1"/>
            <rotate y="1" angle="-90"/>
            <translate x="2" y="2.25"/>
        </transform>
        <ref id="wall"/>
    </shape>
    <shape type="rectangle" id="right_back">
        <transform name="to_world">
            <scale x="0.4" y="0.6" z="1"/>
            <rotate y="1" angle="-90"/>
            <translate x="2" y="1.4" z="-1.6"/>
        </transform>
        <ref id="wall"/>
    </shape>
    <shape type="rectangle" id="right_front">
        <transform name="to_world">
            <scale x="0.8" y="0.6" z="1"/>
            <rotate y="1" angle="-90"/>
            <translate x="2" y="1.4" z="1.2"/>
        </transform>
        <ref id="wall"/>
    </shape>

    <shape type="sphere" id="metal">
        <point name="center" x="0.4" y="0.45" z="-0.9"/>
        <float name="radius" value="0.45"/>
        <bsdf type="roughconductor">
            <string name="material" value="Cu"/>
            <float name="alpha" value="0.15"/>
        </bsdf>
    </shape>

    <shape type="cube" id="block">
        <transform name="to_world">
            <scale x="0.35" y="0.4" z="0.35"/>
            <rotate y="1" angle="20"/>
            <translate x="-0.5" y="0.4" z="0.2"/>
        </transform>
        <bsdf type="roughplastic">
            <float name="alpha" value="0.25"/>
            <rgb name="diffuse_reflectance" value="0.15, 0.35, 0.6"/>
        </bsdf>
    </shape>
</scene>
