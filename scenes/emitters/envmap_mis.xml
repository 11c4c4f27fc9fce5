<!-- Mitsuba's envmap with MIS compensation (Karlik et al. 2019); for the report's envmap-mis method.
     Takes $envmap and $scale from the including scene. -->
<scene version="3.0.0">
    <emitter type="envmap" id="environment">
        <string name="filename" value="$envmap"/>
        <float name="scale" value="$scale"/>
        <boolean name="mis_compensation" value="true"/>
    </emitter>
</scene>
