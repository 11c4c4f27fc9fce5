<!-- Held out, and written the way a Mitsuba user writes a scene: none of this project's <default>
     parameters, Mitsuba's own envmap (the shared museum map, rotated and scaled), the user's own path
     tracer; its map is the one parameter (envmap, relative to this file). The report compares samplers on
     it by swapping its emitter per method
     (README, "In your own scene": the command there with this file for my_scene.xml; the report
     takes max_depth 8 from its integrator). Nothing in this project was tuned on it. -->
<scene version="3.0.0">
    <default name="envmap" value="../../../shared/envmaps/museum.exr"/>

    <integrator type="path">
        <integer name="max_depth" value="8"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="32"/>
        <transform name="to_world">
            <lookat origin="4.4, 1.7, 5.0" target="0, 0.4, -0.2" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="64"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="480"/>
            <integer name="height" value="320"/>
        </film>
    </sensor>

    <emitter type="envmap">
        <string name="filename" value="$envmap"/>
        <float name="scale" value="0.8"/>
        <transform name="to_world">
            <rotate y="1" angle="130"/>
        </transform>
    </emitter>

    <shape type="cylinder">
        <point name="p0" x="-0.9" y="0" z="-0.3"/>
        <point name="p1" x="-0.9" y="1.1" z="-0.3"/>
        <float name="radius" value="0.3"/>
        <bsdf type="roughconductor">
            <string name="material" value="Al"/>
            <float name="alpha" value="0.08"/>
        </bsdf>
    </shape>
    <shape type="sphere">
        <point name="center" x="0.2" y="0.45" z="0.5"/>
        <float name="radius" value="0.45"/>
        <bsdf type="roughplastic">
            <rgb name="diffuse_reflectance" value="0.15, 0.35, 0.2"/>
            <float name="alpha" value="0.2"/>
        </bsdf>
    </shape>
    <shape type="cube">
        <transform name="to_world">
            <scale x="0.35" y="0.35" z="0.35"/>
            <rotate y="1" angle="25"/>
            <translate x="0.9" y="0.35" z="-0.6"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.75, 0.7, 0.6"/>
        </bsdf>
    </shape>
    <shape type="disk">
        <transform name="to_world">
            <scale value="0.5"/>
            <rotate x="1" angle="-55"/>
            <translate x="-0.1" y="0.5" z="-1.0"/>
        </transform>
        <bsdf type="twosided">
            <bsdf type="principled">
                <rgb name="base_color" value="0.8, 0.3, 0.1"/>
                <float name="roughness" value="0.35"/>
                <float name="metallic" value="0.5"/>
            </bsdf>
        </bsdf>
    </shape>
    <shape type="rectangle">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="8"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.45, 0.45, 0.45"/>
        </bsdf>
    </shape>
</scene>
