<!-- The seed paper's test case: diffuse objects under the blocky map (hard-edged blocks on black, whose
     low-order SH reconstruction rings strongly negative). Nothing hides the lower hemisphere: two of
     the blocks light the objects from below.

     Parameters: emitter (sh_envmap, envmap or sh_envmap_manual), envmap, scale, method (sh_envmap only),
     spp, res, max_depth; see main.xml. -->
<scene version="3.0.0">
    <default name="emitter" value="sh_envmap"/>
    <default name="envmap" value="maps/blocky.exr"/>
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
            <lookat origin="0, 0.8, 4.5" target="0, 0, 0" up="0, 1, 0"/>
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

    <shape type="sphere" id="sphere">
        <point name="center" x="-0.7" y="0" z="0"/>
        <float name="radius" value="0.9"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.8, 0.8, 0.8"/>
        </bsdf>
    </shape>

    <shape type="cube" id="box">
        <transform name="to_world">
            <scale value="0.5"/>
            <rotate x="1" angle="20"/>
            <rotate y="1" angle="35"/>
            <translate x="1.1" y="-0.1" z="0.3"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.6, 0.6, 0.6"/>
        </bsdf>
    </shape>
</scene>
