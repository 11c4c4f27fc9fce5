<!-- The main demo: a diffuse box and a glossy gold sphere on a grey floor under an environment map.

     Parameters (-D key=value on the command line, keyword arguments of mitsuba_plugin.load_file):
       emitter    sh_envmap (this project's emitter), envmap (Mitsuba's) or sh_envmap_manual
                  (sh_envmap with order, depth, epsilon given: see emitters/sh_envmap_manual.xml)
       envmap     lat-long map, relative to this file or to the working directory, or absolute
       scale      radiance scale of the map
       method     sh_envmap's warp: robust, offset, clamp or uniform (not for envmap)
       spp, res   samples per pixel, image width = height
       max_depth  path length of the path tracer -->
<scene version="3.0.0">
    <default name="emitter" value="sh_envmap"/>
    <default name="envmap" value="maps/studio.exr"/>
    <default name="scale" value="1"/>
    <default name="spp" value="64"/>
    <default name="res" value="256"/>
    <default name="max_depth" value="8"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="38"/>
        <transform name="to_world">
            <lookat origin="0, 1.7, 5.2" target="0, 0.55, 0" up="0, 1, 0"/>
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

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="40"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.45, 0.45, 0.45"/>
        </bsdf>
    </shape>

    <shape type="cube" id="box">
        <transform name="to_world">
            <scale value="0.55"/>
            <rotate y="1" angle="30"/>
            <translate x="-0.95" y="0.55" z="0.2"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.7, 0.25, 0.15"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="sphere">
        <point name="center" x="0.85" y="0.7" z="-0.2"/>
        <float name="radius" value="0.7"/>
        <bsdf type="roughconductor">
            <string name="material" value="Au"/>
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.15"/>
        </bsdf>
    </shape>
</scene>
