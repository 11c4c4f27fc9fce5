<!-- sh_envmap's product sampling (environment x clamped cosine at each shading point) with its settings
     given, e.g. -D emitter=sh_envmap_product -D product_bins=7 -D compensation=0. Defaults: those of
     sh_envmap (see its docstring). Takes $envmap and $scale from the including scene. -->
<scene version="3.0.0">
    <default name="product_bins" value="9"/>
    <default name="product_cells" value="32"/>
    <default name="epsilon" value="0.0001"/>
    <default name="compensation" value="0.5"/>

    <emitter type="sh_envmap" id="environment">
        <string name="filename" value="$envmap"/>
        <float name="scale" value="$scale"/>
        <string name="method" value="product"/>
        <integer name="product_bins" value="$product_bins"/>
        <integer name="product_cells" value="$product_cells"/>
        <float name="epsilon" value="$epsilon"/>
        <float name="compensation" value="$compensation"/>
    </emitter>
</scene>
