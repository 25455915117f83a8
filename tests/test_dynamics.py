"""pm_medium.dynamics: the particle system of the paper's time-step loop (numpy only, no renders).

What is checked: the same seed gives the same states bit for bit (and another seed others); a
state saved to .npz and resumed continues exactly as the uninterrupted run; particles are never
NaN (random settings, hypothesis); lifetime removal at the exact step; the emitter's count after
T seconds against Poisson(rate T) (bound: 5 standard deviations per seed, 4 for the pooled count
of ten seeds); emitters' regions; the curl noise divergence-free by central differences, and
equal to the finite-difference curl of its potential; the drift against the ODE's solution; bad
input names the parameter and the value.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pm_medium.dynamics import (
    CurlField,
    CurlNoise,
    Dynamics,
    Emitter,
    Simulation,
    State,
)

DT = 1 / 24


def plume(seed=0, **kw):
    base = {
        "seed": seed,
        "emitters": [Emitter(center=(0, 0, 0), rate=3000, size=0.1, velocity=(0, 0.4, 0), jitter=0.05)],
        "buoyancy": (0, 0.8, 0),
        "drag": 2.0,
        "lifetime": 2.0,
        "turbulence": CurlNoise(amplitude=0.2, scale=0.8, modes=8, frequency=0.3),
    }
    base.update(kw)
    return Dynamics(**base)


def run(dyn, steps, dt=DT, **init):
    sim = Simulation(dyn, **init)
    for _ in range(steps):
        sim.step(dt)
    return sim


def same_state(a: State, b: State):
    assert a.count == b.count
    assert np.array_equal(a.positions, b.positions)
    assert np.array_equal(a.velocities, b.velocities)
    assert np.array_equal(a.ages, b.ages)
    assert a.time == b.time and a.steps == b.steps
    assert a.rng.bit_generator.state == b.rng.bit_generator.state


def test_same_seed_same_states_other_seed_others():
    a, b = run(plume(7), 30), run(plume(7), 30)
    same_state(a.state, b.state)
    assert a.state.count > 1000
    c = run(plume(8), 30)
    assert c.state.count != a.state.count or not np.array_equal(c.state.positions, a.state.positions)


def test_a_particles_motion_does_not_depend_on_the_others():
    """The module's promise: a step is the same operations per particle whatever the particle
    count, so particles stepped alongside 30000 others move bit for bit as they do alone (a
    BLAS product over the modes promises no such thing: its kernels may round rows by their
    place in a block)."""
    dyn = Dynamics(turbulence=CurlNoise(amplitude=0.4, scale=0.8, modes=12), wind=(0.1, 0.0, 0.0), drag=1.5)
    rng = np.random.default_rng(3)
    few = rng.uniform(-1, 1, (777, 3))
    many = np.concatenate([rng.uniform(-1, 1, (12345, 3)), few, rng.uniform(-1, 1, (17000, 3))])
    a = run(dyn, 3, initial=few)
    b = run(dyn, 3, initial=many)
    np.testing.assert_array_equal(b.state.positions[12345 : 12345 + 777], a.state.positions)
    np.testing.assert_array_equal(b.state.velocities[12345 : 12345 + 777], a.state.velocities)


def test_resume_equals_uninterrupted_bit_for_bit(tmp_path):
    dyn = plume(3, buoyancy_decay=0.5, wind=(0.1, 0, 0))
    init = {"initial": np.random.default_rng(0).normal(0, 0.2, (500, 3)), "initial_ages": "uniform"}
    whole = run(dyn, 40, **init)
    half = run(dyn, 17, **init)
    path = half.save(tmp_path / "s.npz")
    resumed = Simulation.resume(dyn, path)
    for _ in range(23):
        resumed.step(DT)
    same_state(whole.state, resumed.state)


def test_state_file_holds_everything(tmp_path):
    sim = run(plume(1), 10)
    sim.save(tmp_path / "s.npz")
    with np.load(tmp_path / "s.npz") as z:
        assert {"positions", "velocities", "ages", "rng_state", "time", "steps", "settings"} <= set(z.files)
    back = State.load(tmp_path / "s.npz")
    same_state(sim.state, back)
    assert back.settings == plume(1).to_json()
    assert not list(tmp_path.glob(".*tmp*"))  # written through a temporary name, renamed


def test_a_state_without_particles_saves_loads_and_steps(tmp_path):
    """A gas that has died away: its state round-trips through a file, and a simulation resumed
    from it goes on (its emitter, here, brings new particles)."""
    dyn = Dynamics(lifetime=0.25, emitters=[Emitter(rate=0)])
    sim = Simulation(dyn, initial=np.zeros((50, 3)))
    sim.step(0.5)
    assert sim.state.count == 0
    sim.save(tmp_path / "empty.npz")
    back = State.load(tmp_path / "empty.npz")
    same_state(sim.state, back)
    assert back.positions.shape == (0, 3) and back.ages.shape == (0,)
    again = Simulation.resume(dyn, tmp_path / "empty.npz")
    again.step(0.5)
    assert again.state.count == 0
    lit = Dynamics(lifetime=0.25, emitters=[Emitter(rate=400)])
    sim = Simulation(lit, initial=np.zeros((0, 3)))
    sim.save(tmp_path / "start.npz")
    resumed = Simulation.resume(lit, tmp_path / "start.npz")
    resumed.step(0.1)
    assert resumed.state.count > 0


def test_resume_with_other_settings_is_refused(tmp_path):
    run(plume(1), 3).save(tmp_path / "s.npz")
    with pytest.raises(ValueError, match=r"other dynamics settings \(differing: drag\)"):
        Simulation.resume(plume(1, drag=3.0), tmp_path / "s.npz")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz: not a pm_medium simulation state"):
        State.load(tmp_path / "bad.npz")
    # A state cut short (a full disk, a copy stopped), an array saved under the name, an empty
    # file: each was a traceback of its own (BadZipFile, TypeError, EOFError).
    whole = (tmp_path / "s.npz").read_bytes()
    np.save(tmp_path / "array.npy", np.zeros((4, 3)))
    for name, data in (
        ("cut.npz", whole[: len(whole) // 2]),
        ("array.npz", (tmp_path / "array.npy").read_bytes()),
        ("empty.npz", b""),
    ):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ValueError, match=f"{name}: not a pm_medium simulation state"):
            State.load(tmp_path / name)
        with pytest.raises(ValueError, match=f"{name}: not a pm_medium simulation state"):
            Simulation.resume(plume(1), tmp_path / name)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32),
    dt=st.floats(1e-3, 0.5),
    drag=st.floats(0, 50),
    amp=st.floats(0, 5),
    scale=st.floats(0.05, 5),
    decay=st.floats(0, 5),
    jitter=st.floats(0, 2),
    lifetime=st.floats(0.05, 5),
)
def test_particles_never_nan(seed, dt, drag, amp, scale, decay, jitter, lifetime):
    dyn = Dynamics(
        seed=seed,
        emitters=[Emitter(rate=400, shape="sphere", size=0.2, jitter=jitter)],
        drag=drag,
        buoyancy_decay=decay,
        lifetime=lifetime,
        turbulence=CurlNoise(amplitude=amp, scale=scale, modes=4),
    )
    sim = Simulation(dyn, initial=np.zeros((50, 3)))
    for _ in range(12):
        s = sim.step(dt)
        assert np.isfinite(s.positions).all() and np.isfinite(s.velocities).all()
        assert np.isfinite(s.ages).all() and (s.ages < lifetime).all()


def test_lifetime_removes_at_the_step_age_reaches_it():
    # dt = 1/8 is exact in binary: after 7 steps ages are 0.875, after 8 exactly 1.0 = lifetime.
    dyn = Dynamics(lifetime=1.0, emitters=[Emitter(rate=0)])
    sim = Simulation(dyn, initial=np.zeros((100, 3)))
    for _ in range(7):
        sim.step(0.125)
    assert sim.state.count == 100
    sim.step(0.125)
    assert sim.state.count == 0
    # With an emitter, no particle is ever as old as its lifetime, and the count settles at
    # about rate * lifetime.
    sim = run(plume(2, lifetime=0.5), 60)
    assert sim.state.ages.max() < 0.5
    assert abs(sim.state.count - 3000 * 0.5) < 5 * math.sqrt(1500)


def test_bounds_remove_particles_that_leave():
    dyn = Dynamics(wind=(1.0, 0, 0), buoyancy=(0, 0, 0), bounds=[[-1, -1, -1], [1, 1, 1]])
    sim = Simulation(dyn, initial=[[0.0, 0, 0], [0.95, 0, 0]])
    sim.step(0.1)
    assert sim.state.count == 1 and sim.state.positions[0, 0] == pytest.approx(0.1)


def test_emitter_extent_holds_its_samples():
    """``extent`` is a box around each region, by hand, and no sample falls outside it."""
    ems = [
        Emitter(shape="box", size=(0.1, 0.2, 0.3)),
        Emitter(shape="sphere", size=0.5),
        Emitter(shape="disk", size=1.0, normal=(1, 0, 0)),  # in the y-z plane: (0, 1, 1)
        Emitter(shape="disk", size=2.0, normal=(1, 1, 0)),  # sin 45 deg = sqrt(1/2) off x and y
        Emitter(shape="point", center=(1, 2, 3)),
    ]
    h = math.sqrt(0.5)
    expect = [(0.1, 0.2, 0.3), (0.5,) * 3, (0, 1, 1), (2 * h, 2 * h, 2), (0, 0, 0)]
    rng = np.random.default_rng(0)
    for e, x in zip(ems, expect):
        np.testing.assert_allclose(e.extent(), x, atol=1e-12)
        pos, _ = e.sample(rng, 2000)
        assert np.all(np.abs(pos - np.asarray(e.center)) <= e.extent() + 1e-12), e.shape


def test_emitters_that_touch_the_bounds_or_emit_nothing_are_allowed():
    """Only an emitter whose whole region lies outside the bounds is refused: one straddling
    their face emits (its inner half stays), and one with rate 0 emits nothing anyway."""
    box = [[-1, -1, -1], [1, 1, 1]]
    # About 1000 emitted, a fifth of the disk's area inside (x <= 1): about 200 stay.
    straddling = Dynamics(emitters=[{"center": [1.05, 0, 0], "size": 0.1, "rate": 1e6}], bounds=box, drag=0)
    sim = Simulation(straddling)
    sim.step(1e-3)
    assert 50 < sim.state.count < 500 and np.all(sim.state.positions[:, 0] <= 1.0)
    Dynamics(emitters=[{"center": [5, 0, 0], "rate": 0.0}], bounds=box)


def test_emitter_rate_is_poisson():
    # No lifetime: the count after T seconds is Poisson(rate T) = Poisson(2000), sd 44.7.
    rate, steps, dt = 500.0, 80, 0.05
    lam = rate * steps * dt
    counts = [run(Dynamics(seed=s, emitters=[Emitter(rate=rate)]), steps, dt).state.count for s in range(10)]
    for c in counts:  # each within 5 sd (false alarm ~6e-7 per seed)
        assert abs(c - lam) < 5 * math.sqrt(lam), (c, lam)
    # Pooled: Poisson(10 lam), within 4 sd (false alarm ~6e-5)
    assert abs(sum(counts) - 10 * lam) < 4 * math.sqrt(10 * lam), (sum(counts), 10 * lam)
    # and not a fixed count: the ten seeds do not all agree
    assert len(set(counts)) > 1


def test_emitter_regions_and_birth_spread():
    rng = np.random.default_rng(0)
    p, _ = Emitter(shape="box", center=(1, 2, 3), size=(0.1, 0.2, 0.3)).sample(rng, 5000)
    assert (np.abs(p - [1, 2, 3]) <= [0.1, 0.2, 0.3]).all()
    p, _ = Emitter(shape="sphere", center=(0, 1, 0), size=0.5).sample(rng, 5000)
    r = np.linalg.norm(p - [0, 1, 0], axis=1)
    assert r.max() <= 0.5 and np.median(r) == pytest.approx(0.5 * 0.5 ** (1 / 3), rel=0.05)
    p, v = Emitter(shape="disk", center=(0, 0, 0), size=0.3, normal=(0, 0, 2), velocity=(0, 0, 1), jitter=0.0).sample(
        rng, 5000
    )
    assert np.abs(p[:, 2]).max() < 1e-12 and np.hypot(p[:, 0], p[:, 1]).max() <= 0.3
    assert np.array_equal(v, np.tile([0.0, 0, 1], (5000, 1)))
    p, _ = Emitter(shape="point", center=(1, 1, 1)).sample(rng, 3)
    assert np.array_equal(p, np.ones((3, 3)))
    # Born at uniform times within the step: ages spread over [0, dt).
    sim = run(Dynamics(emitters=[Emitter(rate=5000, velocity=(0, 1, 0))], buoyancy=(0, 0, 0), drag=0.0), 1, 0.1)
    assert 0 <= sim.state.ages.min() and sim.state.ages.max() < 0.1
    assert np.allclose(sim.state.positions[:, 1], sim.state.ages)  # moved by v for its age


def fd_jacobian(f, x, h):
    """J[n, i, j] = d f_i / d x_j at points x (N, 3), central differences of step h."""
    cols = []
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.stack(cols, axis=2)


@pytest.mark.parametrize("backend", CurlField.BACKENDS)
def test_curl_noise_is_divergence_free(backend):
    field = CurlField(
        CurlNoise(amplitude=0.5, scale=0.7, modes=12, frequency=0.4), np.random.default_rng(5), backend=backend
    )
    x = np.random.default_rng(1).uniform(-2, 2, (3000, 3))
    t = 0.37

    def div(h):
        J = fd_jacobian(lambda p: field.velocity(p, t), x, h)
        return J, J[:, 0, 0] + J[:, 1, 1] + J[:, 2, 2]

    J, d1 = div(2e-4)
    _, d2 = div(1e-4)
    size = np.abs(J).max(axis=(1, 2))  # the derivatives whose sum cancels
    assert np.median(size) > 1.0
    # What is left is the differences' own O(h^2) error, (k h)^2 / 6 ~ 1e-5 of the terms at the
    # largest wavenumber k = 2 pi / (scale / 4), shrinking 4x when h halves.
    assert np.max(np.abs(d1) / size) < 2e-5
    assert np.max(np.abs(d2)) < 0.3 * np.max(np.abs(d1))
    # The same test sees the divergence of a field that has one (the potential, not its curl).
    Jp = fd_jacobian(lambda p: field.potential(p, t), x, 2e-4)
    assert np.median(np.abs(Jp[:, 0, 0] + Jp[:, 1, 1] + Jp[:, 2, 2])) > 100 * np.max(np.abs(d1))
    # The analytic velocity is the curl of the potential.
    curl = np.stack([Jp[:, 2, 1] - Jp[:, 1, 2], Jp[:, 0, 2] - Jp[:, 2, 0], Jp[:, 1, 0] - Jp[:, 0, 1]], 1)
    assert np.abs(curl - field.velocity(x, t)).max() < 1e-4 * np.abs(curl).max()
    # Normalised: the RMS speed over space is the amplitude.
    far = np.random.default_rng(2).uniform(-50, 50, (200000, 3))
    assert np.sqrt(np.mean(np.sum(field.velocity(far, t) ** 2, axis=1))) == pytest.approx(0.5, rel=0.05)


def test_drjit_mode_sums_equal_numpys_and_compile_once():
    """The Dr.Jit kernel (the default where its LLVM backend runs) against numpy's elementwise
    passes, the same sums with numpy's sine and cosine: they agree to float64 rounding (a few
    ulp of the largest term), and steps at other times and particle counts launch the same
    compiled kernel (its constants and the time are opaque)."""
    import drjit as dr

    settings_ = CurlNoise(amplitude=0.5, scale=0.7, modes=12, frequency=0.4)
    jit, ref = (CurlField(settings_, np.random.default_rng(5), backend=b) for b in ("drjit", "numpy"))
    assert CurlField(settings_, np.random.default_rng(5)).backend == "drjit"  # LLVM >= 16 here (dev.sh)
    rng = np.random.default_rng(9)
    old = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        hashes = []
        for n, t in ((5000, 0.0), (3001, 0.37), (12000, 2.5)):
            x = rng.uniform(-3, 3, (n, 3))
            dr.kernel_history()  # clear
            v = jit.velocity(x, t)
            hashes.append(frozenset(str(k["hash"]) for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT))
            np.testing.assert_allclose(v, ref.velocity(x, t), rtol=0, atol=1e-14 * np.abs(ref.c).sum())
            np.testing.assert_allclose(
                jit.potential(x, t), ref.potential(x, t), rtol=0, atol=1e-14 * np.abs(ref.a).sum()
            )
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, old)
    assert hashes[0] and all(h == hashes[0] for h in hashes), hashes
    with pytest.raises(ValueError, match="backend='cupy' is not one of drjit, numpy"):
        CurlField(settings_, np.random.default_rng(5), backend="cupy")


@pytest.mark.parametrize(
    "kw",
    [
        {},  # the plume: turbulence, no fade
        {"buoyancy_decay": 0.7, "wind": (0.2, 0.0, -0.1)},  # the buoyancy fading with age (numpy's exp)
        {"turbulence": CurlNoise(amplitude=0.0), "drag": 0.0},  # no turbulence: the wind alone; no drag
    ],
)
def test_fused_move_is_numpys_passes_bit_for_bit(kw):
    """A step's move as one Dr.Jit kernel (the default where its LLVM backend runs) against the
    same move as numpy passes around the Dr.Jit sums of the modes: the same float64 operations
    per particle, so the same bits, at several particle counts, times and step lengths; and
    one compiled kernel serves them all."""
    import drjit as dr

    sim = Simulation(plume(4, **kw))
    assert sim.field.backend == "drjit"  # LLVM >= 16 here (dev.sh)
    rng = np.random.default_rng(11)
    old = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        hashes = []
        for n, t, dt in ((4000, 0.0, DT), (1234, 0.81, 0.013), (9001, 3.5, 0.25)):
            x, v = rng.uniform(-1, 1, (n, 3)), rng.normal(0, 0.3, (n, 3))
            age = rng.uniform(0, 2, n)
            dr.kernel_history()  # clear
            fused = sim._move_drjit(x, v, age, t, dt)
            hashes.append(frozenset(str(k["hash"]) for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT))
            passes = sim._move(x, v, age, t, dt)
            for a, b in zip(fused, passes):
                np.testing.assert_array_equal(a, b)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, old)
    assert hashes[0] and all(h == hashes[0] for h in hashes), hashes


def test_a_simulation_without_drjit_steps_as_with_it():
    """Where Dr.Jit's LLVM backend cannot run, a step is numpy's throughout (``CurlField``'s
    numpy sums, ``Simulation._move``): the same particles, to numpy's cosine against Dr.Jit's
    (an ulp or so a step), after 30 steps of the plume with a fading buoyancy."""
    jit, ref = Simulation(plume(6, buoyancy_decay=0.5)), Simulation(plume(6, buoyancy_decay=0.5))
    ref.field.backend = "numpy"  # as CurlField picks where llvm_usable() is False
    for _ in range(30):
        jit.step(DT)
        ref.step(DT)
    a, b = jit.state, ref.state
    assert a.count == b.count > 1000 and np.array_equal(a.ages, b.ages)
    np.testing.assert_allclose(a.positions, b.positions, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.velocities, b.velocities, rtol=0, atol=1e-12)
    assert not np.array_equal(a.positions, b.positions)  # the two paths did run: their cosines differ


def test_drift_follows_the_ode():
    # No flow: v' = b - c v from v(0) = 0, so y(t) = (b/c) t - (b/c^2) (1 - e^{-ct}).
    b, c = 0.8, 2.0
    sim = Simulation(
        Dynamics(buoyancy=(0, b, 0), drag=c), initial=np.zeros((1, 3)), initial_velocities=np.zeros((1, 3))
    )
    for _ in range(48):
        sim.step(DT)
    t = sim.state.time
    assert sim.state.velocities[0, 1] == pytest.approx(b / c * (1 - math.exp(-c * t)), rel=1e-12)
    assert sim.state.positions[0, 1] == pytest.approx(b / c * t - b / c**2 * (1 - math.exp(-c * t)), rel=1e-3)
    # Default initial velocity: the drift of a particle born at rest at its age (old ones at
    # their terminal drift, so a given gas moves steadily from frame 0; new ones at rest).
    sim = Simulation(
        Dynamics(buoyancy=(0, b, 0), drag=c, wind=(0.5, 0, 0)), initial=np.zeros((2, 3)), initial_ages=[40.0, 0.0]
    )
    assert np.allclose(sim.state.velocities, [[0, b / c, 0], [0, 0, 0]], rtol=1e-12, atol=0)
    sim.step(0.5)
    assert np.allclose(sim.state.positions[0], [0.25, 0.2, 0], rtol=1e-12)
    # A vanishing drag is no drag: no division blows up.
    sim = Simulation(Dynamics(buoyancy=(0, 1, 0), drag=5e-324), initial=np.zeros((1, 3)), initial_ages=[1.0])
    assert sim.state.velocities[0, 1] == 1.0
    assert sim.step(0.5).velocities[0, 1] == 1.5


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: Simulation(Dynamics()).step(-0.1), r"'dt' = -0.1 must be > 0"),
        (lambda: Simulation(Dynamics()).step(0), r"'dt' = 0 must be > 0"),
        (lambda: Simulation(Dynamics()).step(float("nan")), r"'dt' = nan must be finite"),
        (lambda: Emitter(rate=-5), r"emitter: parameter 'rate' = -5 must be >= 0"),
        (lambda: Dynamics(lifetime=0), r"'lifetime' = 0 must be > 0"),
        (lambda: Dynamics(lifetime=-1.0), r"'lifetime' = -1.0 must be > 0"),
        (lambda: Dynamics(wind=(0, float("nan"), 0)), r"'wind' = .* must be finite"),
        (lambda: Dynamics(drag=float("nan")), r"'drag' = nan must be finite"),
        (lambda: Dynamics(emitters=[{"rate": 1, "colour": 2}]), r"emitters\[0\]: unknown parameter 'colour'"),
        (lambda: Dynamics(emitters=[{"rate": -1}]), r"emitters\[0\]: parameter 'rate' = -1 must be >= 0"),
        (lambda: Dynamics(emitters=[{"velocity": [0, "x", 0]}]), r"'velocity' = .* must be 3 numbers"),
        (lambda: Dynamics(turbulence={"amplitude": -1}), r"turbulence: parameter 'amplitude' = -1"),
        (lambda: Dynamics(turbulence={"modes": 0}), r"turbulence: parameter 'modes' = 0 must be in \[1, 64\]"),
        (lambda: Dynamics(bounds=[[0, 0, 0], [1, -1, 1]]), r"'bounds' .* lower corner must not exceed"),
        (lambda: Dynamics.from_dict({"gravity": 1}), r"dynamics: unknown parameter 'gravity'"),
        (
            lambda: Simulation(Dynamics(), initial=[[0, 0, 0], [1, float("nan"), 0]]),
            r"'initial positions' has 1 rows with NaN or inf; the first is row 1",
        ),
        (lambda: Emitter(shape="cone"), r"'shape' = 'cone' is not one of box, sphere, disk, point"),
        # (it ran, and every frame was empty: each particle was removed in the step that made it)
        (
            lambda: Dynamics(emitters=[{"rate": 10.0}, {"center": [5, 0, 0], "rate": 1.0}], bounds=[[-1] * 3, [1] * 3]),
            r"emitters\[1\]: its region \(a disk at center \[5, 0, 0\]\) lies outside parameter 'bounds' = "
            r"\[\[-1, -1, -1\], \[1, 1, 1\]\]",
        ),
    ],
)
def test_bad_input_names_parameter_and_value(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_wrong_types_name_the_parameter():
    """(``emitters = 5`` in a --sim file ended in "'int' object is not iterable", and
    ``Simulation(5)`` in "no attribute 'seed'".)"""
    for bad in (5, None, "disk"):
        with pytest.raises(ValueError, match=rf"parameter 'emitters' = {bad!r} must be a list of emitters"):
            Dynamics(emitters=bad)
    for bad in (5, None):
        with pytest.raises(TypeError, match=rf"simulation: 'dynamics' = {bad!r} must be a Dynamics"):
            Simulation(bad)


@pytest.mark.parametrize("normal", [(1e-200, 0, 0), (1e200, 1e200, 0), (0, 3e-310, 0), (2, 1, 0)])
def test_a_disks_normal_may_have_any_length(normal):
    """A disk's normal is any non-zero vector: lengths whose squares under- or overflow float64
    (1e-200, 1e200) made NaN particles and a misleading "use a smaller dt"; against a unit
    normal computed by hand, in extended steps (the vector over its largest component)."""
    n = np.asarray(normal, np.float64)
    m = n / np.abs(n).max()
    unit = m / math.sqrt(float(m @ m))
    em = Emitter(shape="disk", size=0.2, normal=normal, rate=500)
    pos, _ = em.sample(np.random.default_rng(0), 400)
    assert np.isfinite(pos).all()
    assert np.abs(pos @ unit).max() < 1e-15  # in the disk's plane, through the centre
    assert np.sqrt((pos**2).sum(1)).max() <= 0.2 * (1 + 1e-12)
    np.testing.assert_allclose(em.extent(), 0.2 * np.sqrt(1 - unit**2), rtol=1e-12, atol=1e-15)
    sim = Simulation(Dynamics(emitters=[em]))
    sim.step(DT)
    assert sim.state.count > 0 and np.isfinite(sim.state.positions).all()


@pytest.mark.parametrize("backend", CurlField.BACKENDS)
def test_turbulence_far_away_stays_bounded_and_right(backend):
    """Dr.Jit 1.5's float64 cosine is right to about 1e9 and returns values like -4.6e126
    beyond (checked below), so particles run far off got huge velocities from the curl noise.
    Past ``REDUCE_FROM`` the argument is reduced by 2 pi first: the flow there equals numpy's
    (whose cosine reduces exactly) to 1e-12 of its bound up to 1e13, and stays within the bound
    sum_m |c_m| everywhere, up to 1e300."""
    import drjit as dr

    from pm_medium.dynamics import REDUCE_FROM

    assert abs(float(dr.cos(dr.llvm.Float64(1e10))[0])) > 1  # the defect this guards against
    field = CurlField(CurlNoise(amplitude=0.5, scale=0.7, modes=8), np.random.default_rng(3), backend=backend)
    exact = CurlField(CurlNoise(amplitude=0.5, scale=0.7, modes=8), np.random.default_rng(3), backend="numpy")
    bound = np.abs(field.c).sum(axis=0)
    rng = np.random.default_rng(4)
    for r in (10.0, 0.5 * REDUCE_FROM, 2 * REDUCE_FROM, 1e10, 1e13):
        x = r * rng.uniform(0.5, 1.0, (2000, 3)) * rng.choice([-1, 1], (2000, 3))
        np.testing.assert_allclose(field.velocity(x, 0.3), exact.velocity(x, 0.3), rtol=0, atol=1e-12 * bound.max())
    for r in (1e16, 1e100, 1e300):
        u = field.velocity(r * rng.uniform(0.5, 1.0, (2000, 3)), 0.3)
        assert np.isfinite(u).all() and (np.abs(u) <= bound * (1 + 1e-12)).all()


def test_positions_beyond_float32_are_an_error_naming_a_particle():
    """A float64 state the float32 medium cannot hold (finite, beyond 3.4e38) is an error
    naming the particle, not an array of inf that the medium reports as NaN or Inf rows."""
    sim = Simulation(Dynamics(buoyancy=(0, 1e300, 0), drag=0.0), initial=np.zeros((3, 3)))
    sim.step(1.0)
    assert np.isfinite(sim.state.positions).all()
    message = r"at step 1 \(t = 1 s\) particle 0 is at \[0.0, 5e\+299, 0.0\], beyond"
    with pytest.raises(FloatingPointError, match=message):
        sim.state.positions_f32()
    assert run(plume(1), 2).state.positions_f32().dtype == np.float32


def test_emission_beyond_what_a_step_can_hold_is_refused_losing_nothing():
    sim = Simulation(Dynamics(emitters=[{"rate": 10.0}, {"rate": 1e12}]), initial=np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"emitter 1: parameter 'rate' = 1e\+12 emits about 1e\+11 particles"):
        sim.step(0.1)
    assert sim.state.time == 0.0 and len(sim.state.positions) == 3


def test_runaway_step_raises_instead_of_returning_inf():
    sim = Simulation(Dynamics(buoyancy=(0, 1e308, 0), drag=0.0), initial=np.zeros((3, 3)))
    with pytest.raises(FloatingPointError, match="step 1 .* non-finite"):
        sim.step(10.0)
