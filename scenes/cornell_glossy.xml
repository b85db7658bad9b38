<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="resx" value="128"/>
    <default name="resy" value="128"/>

    <integrator type="sgreflect"/>

    <sensor type="perspective">
        <float name="fov" value="39.3"/>
        <string name="fov_axis" value="smaller"/>
        <transform name="to_world">
            <lookat origin="0, 0, 3.9" target="0, 0, 0" up="0, 1, 0"/>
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

    <bsdf type="diffuse" id="white"><rgb name="reflectance" value="0.8, 0.8, 0.8"/></bsdf>
    <bsdf type="diffuse" id="red"><rgb name="reflectance" value="0.57, 0.043, 0.044"/></bsdf>
    <bsdf type="diffuse" id="green"><rgb name="reflectance" value="0.105, 0.378, 0.076"/></bsdf>
    <bsdf type="roughconductor" id="silver">
        <string name="material" value="Ag"/>
        <string name="distribution" value="ggx"/>
        <float name="alpha" value="0.1"/>
    </bsdf>

    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <translate y="-1"/>
        </transform>
        <ref id="white"/>
    </shape>

    <shape type="rectangle" id="ceiling">
        <transform name="to_world">
            <rotate x="1" angle="90"/>
            <translate y="1"/>
        </transform>
        <ref id="white"/>
    </shape>

    <shape type="rectangle" id="back">
        <transform name="to_world">
            <translate z="-1"/>
        </transform>
        <ref id="white"/>
    </shape>

    <shape type="rectangle" id="red_wall">
        <transform name="to_world">
            <rotate y="1" angle="90"/>
            <translate x="-1"/>
        </transform>
        <ref id="red"/>
    </shape>

    <shape type="rectangle" id="green_wall">
        <transform name="to_world">
            <rotate y="1" angle="-90"/>
            <translate x="1"/>
        </transform>
        <ref id="green"/>
    </shape>

    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale x="0.35" y="0.3"/>
            <rotate x="1" angle="90"/>
            <translate y="0.99"/>
        </transform>
        <ref id="white"/>
        <emitter type="area"><rgb name="radiance" value="8, 8, 8"/></emitter>
    </shape>

    <shape type="rectangle" id="panel">
        <transform name="to_world">
            <scale x="0.5" y="0.35"/>
            <rotate x="1" angle="-90"/>
            <rotate z="1" angle="-15"/>
            <translate x="-0.35" y="-0.8606" z="-0.25"/>
        </transform>
        <ref id="silver"/>
    </shape>

    <shape type="cube" id="box">
        <transform name="to_world">
            <scale value="0.25"/>
            <rotate y="1" angle="-20"/>
            <translate x="0.45" y="-0.75" z="0.35"/>
        </transform>
        <ref id="white"/>
    </shape>
</scene>
