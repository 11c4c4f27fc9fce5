<!-- Held out: no default, test or setting of this project was tuned on this scene. Mitsuba's
     principled BSDF as an exporter writes it (spheres of four roughness / metallic pairs, with clearcoat
     and sheen, on a principled floor), seen from a low angle.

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
        <float name="fov" value="38"/>
        <transform name="to_world">
            <lookat origin="0.4, 1.1, 4.6" target="0, 0.45, 0" up="0, 1, 0"/>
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
        <bsdf type="principled">
            <rgb name="base_color" value="0.5, 0.45, 0.4"/>
            <float name="roughness" value="0.7"/>
            <float name="metallic" value="0.0"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="chrome">
        <point name="center" x="-1.35" y="0.4" z="0"/>
        <float name="radius" value="0.4"/>
        <bsdf type="principled">
            <rgb name="base_color" value="0.9, 0.9, 0.9"/>
            <float name="roughness" value="0.25"/>
            <float name="metallic" value="1.0"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="brass">
        <point name="center" x="-0.45" y="0.4" z="-0.3"/>
        <float name="radius" value="0.4"/>
        <bsdf type="principled">
            <rgb name="base_color" value="0.85, 0.65, 0.3"/>
            <float name="roughness" value="0.45"/>
            <float name="metallic" value="0.8"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="lacquer">
        <point name="center" x="0.45" y="0.4" z="0"/>
        <float name="radius" value="0.4"/>
        <bsdf type="principled">
            <rgb name="base_color" value="0.6, 0.05, 0.05"/>
            <float name="roughness" value="0.3"/>
            <float name="metallic" value="0.0"/>
            <float name="clearcoat" value="0.5"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="satin">
        <point name="center" x="1.35" y="0.4" z="-0.2"/>
        <float name="radius" value="0.4"/>
        <bsdf type="principled">
            <rgb name="base_color" value="0.2, 0.4, 0.7"/>
            <float name="roughness" value="0.5"/>
            <float name="metallic" value="0.3"/>
            <float name="sheen" value="0.5"/>
        </bsdf>
    </shape>
</scene>
