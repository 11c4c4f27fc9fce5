<!-- sh_envmap with every warp parameter set by hand (defaults: the seed paper's Fig. 3 setting,
     order 6, depth 8, epsilon 0.1), e.g. -D emitter=sh_envmap_manual -D order=12 -D epsilon=0.05. -->
<scene version="3.0.0">
    <default name="method" value="robust"/>
    <default name="order" value="6"/>
    <default name="depth" value="8"/>
    <default name="epsilon" value="0.1"/>

    <emitter type="sh_envmap" id="environment">
        <string name="filename" value="$envmap"/>
        <float name="scale" value="$scale"/>
        <string name="method" value="$method"/>
        <integer name="order" value="$order"/>
        <integer name="depth" value="$depth"/>
        <float name="epsilon" value="$epsilon"/>
    </emitter>
</scene>
