<!-- A glossy scene: rough conductors and rough plastics of two roughnesses on a grey floor, under an
     environment map; the case for BSDF-side SH sampling (sh_bsdf).

     Parameters (-D key=value on the command line, keyword arguments of mitsuba_plugin.load_file):
       emitter    sh_envmap (this project's emitter), envmap (Mitsuba's) or sh_envmap_manual
                  (sh_envmap with order, depth, epsilon given: see emitters/sh_envmap_manual.xml)
       envmap     lat-long map, relative to this file or to the working directory, or absolute
       scale      radiance scale of the map
       method     sh_envmap's warp: robust, offset, clamp or uniform (not for envmap)
       spp, res   samples per pixel, image width = height
       max_depth  path length of the path tracer
     mitsuba_plugin.load_file(path, bsdf_sampler="sh_bsdf") wraps every BSDF in sh_bsdf. -->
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
        <float name="fov" value="36"/>
        <transform name="to_world">
            <lookat origin="0, 1.9, 5.6" target="0, 0.45, 0" up="0, 1, 0"/>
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

    <!-- Back row: rough conductors (gold, copper); front row: rough plastics. Left: alpha 0.1, right: 0.3. -->
    <shape type="sphere" id="gold_smooth">
        <point name="center" x="-0.8" y="0.5" z="-0.7"/>
        <float name="radius" value="0.5"/>
        <bsdf type="roughconductor">
            <string name="material" value="Au"/>
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.1"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="copper_rough">
        <point name="center" x="0.8" y="0.5" z="-0.7"/>
        <float name="radius" value="0.5"/>
        <bsdf type="roughconductor">
            <string name="material" value="Cu"/>
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.3"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="plastic_smooth">
        <point name="center" x="-0.6" y="0.4" z="0.7"/>
        <float name="radius" value="0.4"/>
        <bsdf type="roughplastic">
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.1"/>
            <rgb name="diffuse_reflectance" value="0.1, 0.25, 0.6"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="plastic_rough">
        <point name="center" x="0.6" y="0.4" z="0.7"/>
        <float name="radius" value="0.4"/>
        <bsdf type="roughplastic">
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.3"/>
            <rgb name="diffuse_reflectance" value="0.6, 0.2, 0.1"/>
        </bsdf>
    </shape>
</scene>
