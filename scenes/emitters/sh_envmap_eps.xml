<!-- sh_envmap's robust warp with a given $epsilon (order and depth automatic); for the report's
     robust-<eps> methods. Takes $envmap and $scale from the including scene. -->
<scene version="3.0.0">
    <default name="epsilon" value="0.01"/>

    <emitter type="sh_envmap" id="environment">
        <string name="filename" value="$envmap"/>
        <float name="scale" value="$scale"/>
        <string name="method" value="robust"/>
        <float name="epsilon" value="$epsilon"/>
    </emitter>
</scene>
