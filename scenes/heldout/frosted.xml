<!-- Held out: no default, test or setting of this project was tuned on this scene (written in the twelfth
     session to check sh_path's generic lobes, for BSDFs whose lobe it does not know). A frosted glass
     ball (`roughdielectric`), a thin translucent curtain (`principledthin`), a panel painted on one
     side and lacquered on the other (`twosided` with two BSDFs) and an aluminium can banded in two
     roughnesses (a `checkerboard` roughness: procedural), beside a diffuse box on a diffuse floor.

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
        <float name="fov" value="42"/>
        <transform name="to_world">
            <lookat origin="2.2, 1.6, 3.3" target="0, 0.5, 0" up="0, 1, 0"/>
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
            <scale value="4"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.5, 0.48, 0.45"/>
        </bsdf>
    </shape>

    <shape type="cylinder" id="can">
        <point name="p0" x="1.2" y="0" z="-0.6"/>
        <point name="p1" x="1.2" y="0.7" z="-0.6"/>
        <float name="radius" value="0.25"/>
        <bsdf type="roughconductor">
            <string name="material" value="Al"/>
            <texture type="checkerboard" name="alpha">
                <float name="color0" value="0.08"/>
                <float name="color1" value="0.35"/>
                <transform name="to_uv">
                    <scale x="8" y="4"/>
                </transform>
            </texture>
        </bsdf>
    </shape>

    <shape type="sphere" id="frosted_ball">
        <point name="center" x="0.5" y="0.45" z="0.5"/>
        <float name="radius" value="0.45"/>
        <bsdf type="roughdielectric">
            <float name="alpha" value="0.15"/>
            <float name="int_ior" value="1.5"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="curtain">
        <transform name="to_world">
            <scale x="0.9" y="0.8" z="1"/>
            <translate x="-0.3" y="0.8" z="-1.2"/>
        </transform>
        <bsdf type="principledthin">
            <rgb name="base_color" value="0.8, 0.75, 0.6"/>
            <float name="roughness" value="0.5"/>
            <float name="diff_trans" value="0.6"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="panel">
        <transform name="to_world">
            <scale x="0.5" y="0.5" z="1"/>
            <rotate y="1" angle="-60"/>
            <translate x="-1.3" y="0.5" z="0.1"/>
        </transform>
        <bsdf type="twosided">
            <bsdf type="diffuse">
                <rgb name="reflectance" value="0.7, 0.3, 0.2"/>
            </bsdf>
            <bsdf type="roughplastic">
                <float name="alpha" value="0.1"/>
                <rgb name="diffuse_reflectance" value="0.1, 0.1, 0.12"/>
            </bsdf>
        </bsdf>
    </shape>

    <shape type="cube" id="box">
        <transform name="to_world">
            <scale value="0.3"/>
            <rotate y="1" angle="30"/>
            <translate x="-0.5" y="0.3" z="-0.1"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.6, 0.6, 0.55"/>
        </bsdf>
    </shape>
</scene>
