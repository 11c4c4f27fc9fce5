<!-- Held out: no default, test or setting of this project was tuned on this scene. A diffuse still
     life (spheres, a cylinder, a box, a back wall and a floor of different albedos) seen from the side,
     with occluders that put parts of the scene in the shadow of any small light.

     Parameters: as scenes/main.xml (emitter, envmap, scale, method, spp, res, max_depth); envmap is
     relative to this file (default: Mitsuba's own sunsky baked to a map, ../maps/mitsuba_sunsky.exr). -->
<scene version="3.0.0">
    <default name="emitter" value="sh_envmap"/>
    <default name="envmap" value="../maps/mitsuba_sunsky.exr"/>
    <default name="scale" value="1"/>
    <default name="spp" value="64"/>
    <default name="res" value="256"/>
    <default name="max_depth" value="8"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world">
            <lookat origin="3.6, 1.4, 3.0" target="-0.2, 0.5, -0.3" up="0, 1, 0"/>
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
            <scale value="6"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.55, 0.5, 0.42"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="wall">
        <transform name="to_world">
            <scale x="3" y="1.2"/>
            <translate x="0" y="1.2" z="-2.2"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.25, 0.3, 0.35"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="big_sphere">
        <point name="center" x="-0.5" y="0.6" z="-0.4"/>
        <float name="radius" value="0.6"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.8, 0.25, 0.2"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="small_sphere">
        <point name="center" x="0.9" y="0.25" z="0.5"/>
        <float name="radius" value="0.25"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.9, 0.9, 0.85"/>
        </bsdf>
    </shape>

    <shape type="cylinder" id="column">
        <point name="p0" x="0.6" y="0" z="-1.2"/>
        <point name="p1" x="0.6" y="1.6" z="-1.2"/>
        <float name="radius" value="0.22"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.6, 0.65, 0.7"/>
        </bsdf>
    </shape>

    <shape type="cube" id="box">
        <transform name="to_world">
            <scale x="0.35" y="0.35" z="0.35"/>
            <rotate y="1" angle="30"/>
            <translate x="-1.2" y="0.35" z="0.9"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.3, 0.6, 0.3"/>
        </bsdf>
    </shape>
</scene>
