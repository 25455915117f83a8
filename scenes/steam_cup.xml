<?xml version="1.0" encoding="utf-8"?>
<!-- Steam rising from a cup of tea on a wooden table, under an area light, beside a glass marble
     filled with a tinted homogeneous medium (a second medium, seen through a dielectric).
     Particles: scripts/make_particles.py (steam.npy, 60 000). Render:
     pm-render scenes/steam_cup.xml  (-D integrator=volpath, -D spp=64, -D k2=60 ...);
     -D particles=FILE renders other particles (a state of pm-animate's, say) in the steam's place. -->
<scene version="3.0.0">
    <default name="particles" value="steam.npy"/>
    <default name="spp" value="16"/>
    <default name="res" value="256"/>
    <default name="fov" value="36"/>
    <default name="target" value="0.15, 0.75, 0"/>
    <!-- the camera: -D fov=9 -D target=x,y,z frames a close-up (scripts/bench_compare.py) -->
    <default name="k2" value="80"/>
    <default name="scale" value="12"/>
    <!-- pmvolpath, volpath or prbvolpath (they take max_depth); lowalbedo takes no max_depth and
         shades surfaces by direct light only, which the marble's glass needs more than -->
    <default name="integrator" value="pmvolpath"/>
    <default name="max_depth" value="8"/>

    <integrator type="$integrator">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="$fov"/>
        <transform name="to_world">
            <lookat origin="0.4, 1.45, 3.4" target="$target" up="0, 1, 0"/>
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

    <medium type="particlemap" id="steam">
        <string name="filename" value="$particles"/>
        <float name="k2" value="$k2"/>
        <integer name="neighbors" value="8"/>
        <float name="w1" value="0.5"/>
        <float name="scale" value="$scale"/>
        <rgb name="albedo" value="0.95, 0.95, 0.95"/>
        <phase type="hg">
            <float name="g" value="0.5"/>
        </phase>
    </medium>

    <!-- The steam fills an invisible box from the tea's surface up; the cup and the table inside
         it keep the steam as their surroundings (they are no medium boundary). -->
    <shape type="cube">
        <transform name="to_world">
            <scale x="0.62" y="0.9" z="0.7"/>
            <translate x="0.14" y="1.2" z="-0.01"/>
        </transform>
        <bsdf type="null"/>
        <ref name="interior" id="steam"/>
    </shape>

    <!-- The cup: an open cylinder with a bottom, and the tea's surface. -->
    <shape type="cylinder">
        <float name="radius" value="0.28"/>
        <point name="p0" x="0" y="0.001" z="0"/>
        <point name="p1" x="0" y="0.45" z="0"/>
        <bsdf type="twosided">
            <bsdf type="roughplastic">
                <rgb name="diffuse_reflectance" value="0.85, 0.83, 0.78"/>
                <float name="alpha" value="0.08"/>
            </bsdf>
        </bsdf>
    </shape>
    <shape type="disk">
        <transform name="to_world">
            <scale value="0.275"/>
            <rotate x="1" angle="-90"/>
            <translate y="0.38"/>
        </transform>
        <bsdf type="roughplastic">
            <rgb name="diffuse_reflectance" value="0.18, 0.08, 0.03"/>
            <float name="alpha" value="0.05"/>
        </bsdf>
    </shape>

    <!-- A glass marble holding a tinted, scattering liquid. -->
    <medium type="homogeneous" id="tint">
        <rgb name="sigma_t" value="0.5, 0.75, 1.0"/>
        <float name="scale" value="6"/>
        <rgb name="albedo" value="0.9, 0.7, 0.4"/>
    </medium>
    <shape type="sphere">
        <point name="center" x="-0.75" y="0.2" z="0.35"/>
        <float name="radius" value="0.2"/>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.5"/>
        </bsdf>
        <ref name="interior" id="tint"/>
    </shape>

    <!-- The table. -->
    <shape type="rectangle">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <scale value="4"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.42, 0.28, 0.16"/>
        </bsdf>
    </shape>

    <shape type="rectangle">
        <transform name="to_world">
            <rotate x="1" angle="90"/>
            <scale value="0.8"/>
            <translate x="-1.4" y="3.2" z="1.0"/>
        </transform>
        <emitter type="area">
            <rgb name="radiance" value="14, 13, 12"/>
        </emitter>
    </shape>

    <emitter type="constant">
        <rgb name="radiance" value="0.08, 0.1, 0.14"/>
    </emitter>
</scene>
