<!-- This project's SH-sampled environment emitter (register the plugin first, e.g. with
     mitsuba_plugin.load_file). Same radiance as envmap; order, depth and epsilon are automatic.
     Takes $envmap and $scale from the including scene; $method is robust, offset, clamp or uniform. -->
<scene version="3.0.0">
    <default name="method" value="robust"/>

    <emitter type="sh_envmap" id="environment">
        <string name="filename" value="$envmap"/>
        <float name="scale" value="$scale"/>
        <string name="method" value="$method"/>
    </emitter>
</scene>
