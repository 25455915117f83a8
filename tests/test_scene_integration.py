"""Mitsuba scene features around the particlemap medium, against Mitsuba's own integrators.

Found by a fresh-eyes test session, each once wrong: a medium on a shape inside an instanced
shape group, and a sensor given to ``mi.render`` apart from the scene inside a medium no shape
refers to, rendered black under ``pmvolpath`` and without the gas under ``lowalbedo``
(``scene_media`` walked ``scene.shapes()`` and the scene's sensors only); ``lowalbedo`` gave
every pixel alpha 1; the medium's phase function was missing from ``mi.traverse``.

Noise: image means over 6 seeds per integrator at 16x16, 32 spp; the mean of each integrator's
seeds has a standard error of about 1% of the image here, and the checks allow 5 of them.
"""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest

import pm_medium

from helpers import blobs

SEEDS = 6
pytestmark = pytest.mark.usefixtures("registered")


def T():
    return mi.ScalarTransform4f()


def gas(**kw):
    return {"type": "particlemap", "positions": mi.TensorXf(blobs(1, 3000)), "scale": 8.0, "albedo": 0.8, **kw}


def camera(origin, target, **kw):
    film = {"type": "hdrfilm", "width": 16, "height": 16, "pixel_format": "rgba", "rfilter": {"type": "box"}}
    return {
        "type": "perspective",
        "to_world": T().look_at(origin=origin, target=target, up=[0, 1, 0]),
        "film": film,
        **kw,
    }


def box():
    return {
        "type": "cube",
        "to_world": T().scale(0.7),
        "bsdf": {"type": "null"},
        "interior": {"type": "ref", "id": "gas"},
    }


SKY = {"type": "constant", "radiance": {"type": "rgb", "value": 0.3}}


def means(scene, integrator, **kw):
    integ = mi.load_dict({"type": integrator})
    return np.array(
        [np.asarray(mi.render(scene, integrator=integ, seed=s, spp=32, **kw))[..., :3].mean() for s in range(SEEDS)]
    )


def agree(a, b):
    se = np.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
    return abs(a.mean() - b.mean()) < 5 * se + 1e-6, (a.mean(), b.mean(), se)


def test_a_medium_in_an_instanced_shape_group_is_rendered():
    scene = pm_medium.load_dict(
        {
            "type": "scene",
            "sensor": camera([0.2, 0.4, 2.6], [0, 0, 0]),
            "gas": gas(),
            "sky": SKY,
            "group": {"type": "shapegroup", "box": box()},
            "instance": {"type": "instance", "shapegroup": {"type": "ref", "id": "group"}},
        }
    )
    volpath = means(scene, "volpath")
    ok, why = agree(volpath, means(scene, "pmvolpath"))  # (it was 0: black)
    assert ok, why
    sky_only = 0.3
    assert abs(means(scene, "lowalbedo").mean() - sky_only) > 0.01  # the gas is there (it read the sky alone)


def test_a_sensor_given_apart_in_a_medium_no_shape_refers_to():
    medium = pm_medium.load_dict(gas())
    scene = pm_medium.load_dict({"type": "scene", "sensor": camera([0, 0, 3], [0, 0, 0]), "sky": SKY})
    inside = mi.load_dict(camera([0, 0, 0.3], [0, 0, -1], medium=medium))
    volpath = means(scene, "volpath", sensor=inside)
    ok, why = agree(volpath, means(scene, "pmvolpath", sensor=inside))
    assert ok, why
    assert volpath.mean() < 0.29  # the gas attenuates the sky (0.3 without it): the check has power


def test_lowalbedo_alpha_is_volpaths():
    """Alpha 0 where a ray meets nothing, 1 where a surface stops it, and in the gas the
    probability that it scatters, as volpath's (it was 1 everywhere). No environment: with one,
    Mitsuba counts a ray that reaches it as valid (alpha 1)."""
    wall = {"type": "rectangle", "to_world": T().translate([0.8, 0, -1.5]).scale(0.5)}
    scene = pm_medium.load_dict(
        {"type": "scene", "sensor": camera([0, 0, 3], [0, 0, 0]), "gas": gas(), "box": box(), "wall": wall}
    )
    alpha = {}
    for name in ("volpath", "lowalbedo"):  # (beer: the same attenuation as volpath's; the
        # paper's sigmoid mode gives 1 - its own attenuation)
        integ = mi.load_dict({"type": name, "attenuation": "beer"} if name == "lowalbedo" else {"type": name})
        alpha[name] = np.mean(
            [np.asarray(mi.render(scene, integrator=integ, seed=s, spp=32))[..., 3] for s in range(4)], 0
        )
    for name, a in alpha.items():
        assert a[0, 0] == 0.0, name  # a corner: nothing there
    assert alpha["lowalbedo"][8, 12] == alpha["volpath"][8, 12] == 1.0  # the wall
    gas_px = alpha["volpath"][6:10, 6:10]
    assert 0.05 < gas_px.mean() < 0.95  # partly opaque gas
    np.testing.assert_allclose(alpha["lowalbedo"][6:10, 6:10].mean(), gas_px.mean(), atol=0.1)


def test_the_phase_function_is_traversed_and_updates():

    def scene(g):
        return pm_medium.load_dict(
            {
                "type": "scene",
                "integrator": {"type": "volpath"},
                "sensor": camera([0, 0, 3], [0, 0, 0]),
                "gas": gas(phase={"type": "hg", "g": g}),
                "box": box(),
                "sky": SKY,
            }
        )

    a = scene(0.3)
    params = mi.traverse(a)
    assert "gas.phase_function.g" in params
    params["gas.phase_function.g"] = 0.7
    params.update()
    np.testing.assert_array_equal(
        np.asarray(mi.render(a, seed=2, spp=8)), np.asarray(mi.render(scene(0.7), seed=2, spp=8))
    )
    assert not np.array_equal(np.asarray(mi.render(a, seed=2, spp=8)), np.asarray(mi.render(scene(0.3), seed=2, spp=8)))
