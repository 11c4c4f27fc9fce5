<!-- Sun and sky: three diffuse pillars and a diffuse sphere on a floor under the generated sun-and-sky
     map (dynamic range above 1e4: a small sun carries most of the power), so the sun's hard shadows and
     the sky's soft light show side by side.

     Parameters: emitter (sh_envmap, envmap or sh_envmap_manual), envmap, scale, method (sh_envmap only),
     spp, res, max_depth; see main.xml. -->
<scene version="3.0.0">
    <default name="emitter" value="sh_envmap"/>
    <default name="envmap" value="maps/sunsky.exr"/>
    <default name="scale" value="1"/>
    <default name="spp" value="64"/>
    <default name="res" value="256"/>
    <default name="max_depth" value="8"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="45"/>
        <transform name="to_world">
            <lookat origin="-1.5, 3.2, 5" target="0, 0.4, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
        </film>
    </sensor>

    <include filename="emitters/$emitter.xml"/>

    <bsdf type="diffuse" id="white">
        <rgb name="reflectance" value="0.7, 0.7, 0.7"/>
    </bsdf>

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="5"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.4, 0.4, 0.4"/>
        </bsdf>
    </shape>

    <shape type="cube" id="pillar_left">
        <transform name="to_world">
            <scale x="0.25" y="0.5" z="0.25"/>
            <translate x="-1.4" y="0.5" z="-0.6"/>
        </transform>
        <ref id="white"/>
    </shape>

    <shape type="cube" id="pillar_middle">
        <transform name="to_world">
            <scale x="0.25" y="0.9" z="0.25"/>
            <translate x="0" y="0.9" z="-1.0"/>
        </transform>
        <ref id="white"/>
    </shape>

    <shape type="cube" id="pillar_right">
        <transform name="to_world">
            <scale x="0.25" y="0.3" z="0.25"/>
            <translate x="1.4" y="0.3" z="-0.6"/>
        </transform>
        <ref id="white"/>
    </shape>

    <shape type="sphere" id="sphere">
        <point name="center" x="0.2" y="0.5" z="0.9"/>
        <float name="radius" value="0.5"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.3, 0.5, 0.8"/>
        </bsdf>
    </shape>
</scene>
