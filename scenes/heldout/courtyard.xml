<!-- Held out: no default, test or setting of this project was tuned on this scene (written in the tenth
     session, after the choice of sh_path's emitter samples, to check that choice on a scene it never
     saw). A corner of two white walls open to the sky, a rough plastic block, an aluminium cylinder and a
     diffuse ball on a rough-plastic tiled floor: occlusion by the walls, light bounced between them, and
     glossy and diffuse surfaces side by side.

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
            <lookat origin="2.6, 1.5, 3.4" target="-0.2, 0.5, -0.3" up="0, 1, 0"/>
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
        <bsdf type="roughplastic">
            <float name="alpha" value="0.35"/>
            <rgb name="diffuse_reflectance" value="0.45, 0.42, 0.38"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="back_wall">
        <transform name="to_world">
            <scale x="2" y="1.2" z="1"/>
            <translate x="0" y="1.2" z="-1.5"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.75, 0.75, 0.72"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="side_wall">
        <transform name="to_world">
            <scale x="1.5" y="1.2" z="1"/>
            <rotate y="1" angle="90"/>
            <translate x="-2" y="1.2" z="0"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.7, 0.72, 0.75"/>
        </bsdf>
    </shape>

    <shape type="cube" id="block">
        <transform name="to_world">
            <scale x="0.35" y="0.35" z="0.35"/>
            <rotate y="1" angle="25"/>
            <translate x="-1.1" y="0.35" z="-0.8"/>
        </transform>
        <bsdf type="roughplastic">
            <float name="alpha" value="0.15"/>
            <rgb name="diffuse_reflectance" value="0.1, 0.25, 0.6"/>
        </bsdf>
    </shape>

    <shape type="cylinder" id="can">
        <point name="p0" x="0.3" y="0" z="-0.6"/>
        <point name="p1" x="0.3" y="0.9" z="-0.6"/>
        <float name="radius" value="0.3"/>
        <bsdf type="roughconductor">
            <string name="material" value="Al"/>
            <float name="alpha" value="0.12"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="ball">
        <point name="center" x="0.9" y="0.3" z="0.5"/>
        <float name="radius" value="0.3"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.7, 0.5, 0.3"/>
        </bsdf>
    </shape>
</scene>
