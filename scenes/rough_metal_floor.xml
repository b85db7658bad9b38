<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="resx" value="128"/>
    <default name="resy" value="128"/>

    <integrator type="sgreflect"/>

    <sensor type="perspective">
        <float name="fov" value="45"/>
        <string name="fov_axis" value="smaller"/>
        <transform name="to_world">
            <lookat origin="0, 1.2, 3" target="0, 0, 0" up="0, 1, 0"/>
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
        <bsdf type="roughconductor">
            <string name="material" value="Al"/>
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.5"/>
        </bsdf>
    </shape>

    <shape type="rectangle" id="wall">
        <transform name="to_world">
            <scale x="1.5" y="1"/>
            <translate y="1" z="-1.2"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.7, 0.7, 0.7"/>
        </bsdf>
    </shape>

    <shape type="disk" id="disk">
        <transform name="to_world">
            <scale value="0.3"/>
            <translate x="0.6" y="0.3" z="0.2"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.8, 0.4, 0.1"/>
        </bsdf>
    </shape>

    <emitter type="directional">
        <vector name="direction" x="0" y="-0.3" z="-1"/>
        <rgb name="irradiance" value="1, 1, 1"/>
    </emitter>
</scene>
