<!-- Mitsuba's own environment emitter; included by the scenes in scenes/ as emitters/$emitter.xml.
     Takes $envmap and $scale from the including scene. -->
<scene version="3.0.0">
    <emitter type="envmap" id="environment">
        <string name="filename" value="$envmap"/>
        <float name="scale" value="$scale"/>
    </emitter>
</scene>
