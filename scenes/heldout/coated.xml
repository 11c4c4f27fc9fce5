<!-- Held out: no default, test or setting of this project was tuned on this scene (written in the twelfth
     session to check sh_path on the BSDFs it served from then on). Coated and layered materials as
     scenes of Mitsuba's gallery use them: a varnished floor and a glazed ball (smooth `plastic`: a
     diffuse base under a mirror coat), a worn copper vase (`blendbsdf` of a diffuse patina and a rough
     conductor), a cut-out screen (`mask` over a rough plastic) and a chrome ball (smooth `conductor`:
     delta, Mitsuba's path behaviour at its vertices).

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
        <float name="fov" value="40"/>
        <transform name="to_world">
            <lookat origin="-1.8, 1.7, 3.6" target="0.2, 0.45, 0" up="0, 1, 0"/>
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
        <bsdf type="plastic">
            <rgb name="diffuse_reflectance" value="0.35, 0.22, 0.12"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="glazed_ball">
        <point name="center" x="-0.7" y="0.4" z="0.4"/>
        <float name="radius" value="0.4"/>
        <bsdf type="plastic">
            <rgb name="diffuse_reflectance" value="0.15, 0.4, 0.3"/>
            <float name="int_ior" value="1.6"/>
        </bsdf>
    </shape>

    <shape type="cylinder" id="vase">
        <point name="p0" x="0.5" y="0" z="-0.3"/>
        <point name="p1" x="0.5" y="1.0" z="-0.3"/>
        <float name="radius" value="0.28"/>
        <bsdf type="blendbsdf">
            <float name="weight" value="0.6"/>
            <bsdf type="diffuse">
                <rgb name="reflectance" value="0.25, 0.45, 0.35"/>
            </bsdf>
            <bsdf type="roughconductor">
                <string name="material" value="Cu"/>
                <float name="alpha" value="0.2"/>
            </bsdf>
        </bsdf>
    </shape>

    <shape type="rectangle" id="screen">
        <transform name="to_world">
            <scale x="0.6" y="0.5" z="1"/>
            <rotate y="1" angle="20"/>
            <translate x="-0.2" y="0.5" z="-1.1"/>
        </transform>
        <bsdf type="mask">
            <texture type="checkerboard" name="opacity">
                <transform name="to_uv">
                    <scale x="6" y="5"/>
                </transform>
            </texture>
            <bsdf type="twosided">
                <bsdf type="roughplastic">
                    <float name="alpha" value="0.25"/>
                    <rgb name="diffuse_reflectance" value="0.7, 0.65, 0.55"/>
                </bsdf>
            </bsdf>
        </bsdf>
    </shape>

    <shape type="sphere" id="chrome_ball">
        <point name="center" x="1.0" y="0.22" z="0.7"/>
        <float name="radius" value="0.22"/>
        <bsdf type="conductor">
            <string name="material" value="Cr"/>
        </bsdf>
    </shape>
</scene>
