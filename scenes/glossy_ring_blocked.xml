<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="resx" value="128"/>
    <default name="resy" value="128"/>

    <integrator type="sgreflect"/>

    <sensor type="perspective">
        <float name="fov" value="38"/>
        <string name="fov_axis" value="smaller"/>
        <transform name="to_world">
            <lookat origin="0, 3.4, 2.6" target="0, 0, -0.3" up="0, 1, 0"/>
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

    <shape type="ply" id="ring">
        <string name="filename" value="half_ring.ply"/>
        <bsdf type="roughconductor">
            <string name="material" value="Au"/>
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.1"/>
        </bsdf>
    </shape>

    <emitter type="point">
        <point name="position" x="0" y="1.6" z="5.0"/>
        <rgb name="intensity" value="80, 80, 80"/>
    </emitter>

    <shape type="cube" id="post">
        <transform name="to_world">
            <scale x="0.08" y="0.3" z="0.08"/>
            <translate x="0.2" y="0.3" z="-0.35"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.3, 0.3, 0.3"/>
        </bsdf>
    </shape>
</scene>
