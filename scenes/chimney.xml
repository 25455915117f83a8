<?xml version="1.0" encoding="utf-8"?>
<!-- Smoke from a chimney in a breeze: the paper's time-step loop as an animation, made by
     pm-animate with the settings of chimney.toml (the command is in that file: 96 frames at 24 per
     second). chimney.npy (100 000 particles) is that run's frame 0 (the positions of
     states/state_00000.npz), so the scene also renders as a still with pm-render. Any frame of a
     run re-renders from its state, the same image at the same settings (with passes 1 and the
     seed pm-animate's seed + the frame), or a better one with more:
     pm-render scenes/chimney.xml -D particles=out/chimney/states/state_00037.npz -D res=960 -->
<scene version="3.0.0">
    <default name="particles" value="chimney.npy"/>
    <default name="spp" value="16"/>
    <default name="res" value="256"/>
    <default name="k2" value="50"/>
    <default name="scale" value="10"/>
    <!-- pmvolpath or volpath (they take max_depth; lowalbedo does not) -->
    <default name="integrator" value="pmvolpath"/>
    <default name="max_depth" value="6"/>

    <integrator type="$integrator">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="42"/>
        <transform name="to_world">
            <lookat origin="1.0, 1.9, 5.4" target="0.8, 1.95, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <medium type="particlemap" id="smoke">
        <string name="filename" value="$particles"/>
        <float name="k2" value="$k2"/>
        <float name="scale" value="$scale"/>
        <rgb name="albedo" value="0.6, 0.6, 0.62"/>
        <phase type="hg">
            <float name="g" value="0.25"/>
        </phase>
    </medium>

    <!-- The smoke fills an invisible box from just above the chimney's top; particles that leave
         it are removed (pm-animate's default bounds: this box). -->
    <shape type="cube">
        <transform name="to_world">
            <scale x="1.65" y="1.05" z="0.95"/>
            <translate x="1.0" y="2.56" z="0"/>
        </transform>
        <bsdf type="null"/>
        <ref name="interior" id="smoke"/>
    </shape>

    <!-- A house: walls, a flat roof, the chimney. -->
    <shape type="cube">
        <transform name="to_world">
            <scale x="0.9" y="0.5" z="0.7"/>
            <translate x="0.3" y="0.5" z="0"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.7, 0.62, 0.5"/>
        </bsdf>
    </shape>
    <shape type="cube">
        <transform name="to_world">
            <scale x="0.98" y="0.04" z="0.78"/>
            <translate x="0.3" y="1.04" z="0"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.3, 0.12, 0.1"/>
        </bsdf>
    </shape>
    <shape type="cube">
        <transform name="to_world">
            <scale x="0.12" y="0.2" z="0.12"/>
            <translate x="-0.2" y="1.3" z="0"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.45, 0.2, 0.14"/>
        </bsdf>
    </shape>

    <!-- The ground. -->
    <shape type="rectangle">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="12"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.3, 0.36, 0.22"/>
        </bsdf>
    </shape>

    <emitter type="directional">
        <vector name="direction" value="-0.5, -1, -0.6"/>
        <rgb name="irradiance" value="3.2, 3.0, 2.7"/>
    </emitter>
    <emitter type="constant">
        <rgb name="radiance" value="0.35, 0.45, 0.6"/>
    </emitter>
</scene>
