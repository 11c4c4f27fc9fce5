<!-- sh_envmap's product sampling (environment x clamped cosine at each shading point) with its settings
     given, e.g. -D emitter=sh_envmap_product -D lobe=offset -D epsilon=0.01. Defaults: the robust lobe,
     epsilon 0.01, 4 product levels. Takes $envmap and $scale from the including scene. -->
<scene version="3.0.0">
    <default name="lobe" value="robust"/>
    <default name="epsilon" value="0.01"/>
    <default name="product_levels" value="4"/>

    <emitter type="sh_envmap" id="environment">
        <string name="filename" value="$envmap"/>
        <float name="scale" value="$scale"/>
        <string name="method" value="product"/>
        <string name="lobe" value="$lobe"/>
        <float name="epsilon" value="$epsilon"/>
        <integer name="product_levels" value="$product_levels"/>
    </emitter>
</scene>
