<?xml version="1.0" encoding="utf-8"?>
<!-- Trails of smoke (the paper's Figure 2): 100k particles rising from three sources, rendered by the
     paper's low-albedo integrator. The paper shows k2 = 100 (left) and k2 = 30 (right):
     pm-render scenes/smoke_trails.xml -D k2=100   /   -D k2=30 -->
<scene version="3.0.0">
    <default name="spp" value="16"/>
    <default name="res" value="256"/>
    <default name="fov" value="38"/>
    <default name="target" value="0, 0.05, 0"/>
    <!-- the camera: -D fov=9 -D target=x,y,z frames a close-up (scripts/bench_compare.py) -->
    <default name="k2" value="100"/>
    <default name="scale" value="6"/>
    <default name="integrator" value="lowalbedo"/>

    <integrator type="$integrator"/>

    <sensor type="perspective">
        <float name="fov" value="$fov"/>
        <transform name="to_world">
            <lookat origin="0, 0.6, 5.6" target="$target" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <medium type="particlemap" id="gas">
        <string name="filename" value="smoke_trails.npy"/>
        <float name="k2" value="$k2"/>
        <integer name="neighbors" value="8"/>
        <float name="w1" value="0.5"/>
        <float name="scale" value="$scale"/>
        <rgb name="albedo" value="0.92, 0.92, 0.95"/>
        <phase type="hg">
            <float name="g" value="0.3"/>
        </phase>
    </medium>

    <!-- The gas fills the interior of an invisible (null) box a little larger than it. -->
    <shape type="cube">
        <transform name="to_world">
            <scale x="1.4" y="1.5" z="1.0"/>
        </transform>
        <bsdf type="null"/>
        <ref name="interior" id="gas"/>
    </shape>

    <shape type="rectangle">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="6"/>
            <translate y="-1.31"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.45, 0.42, 0.38"/>
        </bsdf>
    </shape>

    <shape type="rectangle">
        <transform name="to_world">
            <rotate x="1" angle="90"/>
            <scale value="1.2"/>
            <translate x="-1.5" y="3.5" z="1.5"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="30, 28, 26"/>
        </emitter>
    </shape>

    <emitter type="constant">
        <rgb name="radiance" value="0.25, 0.3, 0.4"/>
    </emitter>
</scene>
