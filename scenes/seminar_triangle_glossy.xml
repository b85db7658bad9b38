<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="resx" value="128"/>
    <default name="resy" value="128"/>

    <integrator type="sgreflect"/>

    <sensor type="perspective">
        <float name="fov" value="40"/>
        <string name="fov_axis" value="smaller"/>
        <transform name="to_world">
            <lookat origin="2.6, 2.4, 4.2" target="0, 0.3, 0.8" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="3"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.5, 0.5, 0.5"/>
        </bsdf>
    </shape>

    <shape type="ply" id="triangle">
        <string name="filename" value="triangle.ply"/>
        <bsdf type="roughconductor">
            <string name="material" value="Ag"/>
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.2"/>
        </bsdf>
    </shape>

    <emitter type="point">
        <point name="position" x="0.0000" y="1.7678" z="1.7678"/>
        <rgb name="intensity" value="20, 20, 20"/>
    </emitter>
</scene>
