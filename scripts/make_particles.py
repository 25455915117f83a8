#!/usr/bin/env python3
"""Generate the particle sets for the paper's figures (Adabala & Manohar, EG 1999).

Writes float32 ``(N, 3)`` ``.npy`` files (scene units, y up, roughly inside [-1, 1]^3):

* ``spiral.npy``        ~20 000 particles: a spiral of gas, thick in the middle, thin at the ends (Fig. 1)
* ``smoke_trails.npy``  ~100 000 particles: a few turbulent smoke plumes rising along +y (Fig. 2)
* ``eg99.npy``          exactly 8 200 particles spelling "EG 99" in the x-y plane (Fig. 3)
* ``steam.npy``         60 000 particles: steam rising from a cup of tea (``scenes/steam_cup.xml``)
* ``chimney.npy``       ~100 000 particles: smoke from a chimney, pm-animate's frame 0 of
                        ``scenes/chimney.xml`` with ``scenes/chimney.toml`` at ``--dt 1/24`` (the
                        simulation's own seed, from the .toml; needs pm_medium and Mitsuba)

Usage::

    python scripts/make_particles.py [--only NAME] [--seed 1999] [--out scenes/]

Output is deterministic for a given seed; each set draws from its own stream, so ``--only`` writes
the same file as a full run. ``eg99`` rasterises text with Pillow, so it needs ``pillow`` installed
and may differ slightly between Pillow versions (the built-in font can change).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

DEFAULT_SEED = 1999
DEFAULT_OUT = Path(__file__).resolve().parent.parent / "scenes"


def spiral(n: int = 20_000, rng: np.random.Generator | None = None) -> np.ndarray:
    """A spiral arm of gas: particles around a conical helix about the y axis.

    The helix makes 2.5 turns, rising from y = -0.75 to 0.75 while its radius grows from 0.3 to 0.75.
    Particles get a Gaussian offset around the curve whose width is largest mid-way and small at
    both ends, and more particles sit mid-way, so the gas is thick in the middle and tapers off.

    Returns an ``(n, 3)`` float32 array of positions in scene units, within about [-1, 1]^3.
    """
    rng = np.random.default_rng() if rng is None else rng
    # Curve parameter with density sin(pi t): inverse CDF of (1 - cos(pi t)) / 2.
    t = np.arccos(1.0 - 2.0 * rng.random(n)) / np.pi
    angle = 2.0 * np.pi * 2.5 * t
    radius = 0.3 + 0.45 * t
    centre = np.stack([radius * np.cos(angle), -0.75 + 1.5 * t, radius * np.sin(angle)], axis=1)
    # Thin enough that eq. 4's falloff at the default k2 = 30 (1/k2 = 0.033) keeps the arm's shape.
    width = 0.01 + 0.045 * np.sin(np.pi * t) ** 1.5
    return (centre + width[:, None] * rng.standard_normal((n, 3))).astype(np.float32)


def smoke_trails(n: int = 100_000, rng: np.random.Generator | None = None, trails: int = 3) -> np.ndarray:
    """A few trails of smoke rising from sources near y = -1 and widening as they go up.

    Each trail's centre line is a random walk in x and z (steps growing with height, as turbulence
    does), plus a curl that winds around it and a gentle shared drift, as if in a light breeze.
    Particles are spread around the centre line with a Gaussian width growing with height, then
    displaced by a few random sinusoidal modes so the plume breaks into wisps instead of a smooth tube.

    Returns an ``(n, 3)`` float32 array of positions in scene units, within about [-1, 1]^3.
    """
    rng = np.random.default_rng() if rng is None else rng
    steps = 256
    h = np.linspace(0.0, 1.0, steps)  # normalised height along each trail
    sources = np.stack(
        [np.linspace(-0.45, 0.45, trails) + rng.uniform(-0.05, 0.05, trails), rng.uniform(-0.15, 0.15, trails)], axis=1
    )  # (trails, 2): x, z
    walk = np.cumsum(rng.standard_normal((trails, steps, 2)) * (0.006 + 0.02 * h)[None, :, None], axis=1)
    phase = rng.uniform(0.0, 2.0 * np.pi, (trails, 1))
    turns = rng.uniform(1.5, 2.5, (trails, 1))
    swirl = 2 * np.pi * turns * h + phase  # (trails, steps)
    curl = (0.1 * h)[None, :, None] * np.stack([np.sin(swirl), np.cos(swirl)], axis=-1)
    drift = np.array([0.12, 0.04]) * (h**2)[:, None]  # shared breeze, stronger higher up
    lateral = sources[:, None, :] + walk + curl + drift[None]  # (trails, steps, 2)

    # Per particle: which trail and how high; slightly more particles low down, where smoke is dense.
    k = rng.integers(0, trails, n)
    hp = rng.random(n) ** 1.25
    f = hp * (steps - 1)
    i0 = np.minimum(f.astype(np.int64), steps - 2)
    w = (f - i0)[:, None]
    centre_xz = lateral[k, i0] * (1.0 - w) + lateral[k, i0 + 1] * w
    centre = np.stack([centre_xz[:, 0], -0.95 + 1.7 * hp, centre_xz[:, 1]], axis=1)
    width = 0.015 + 0.08 * hp
    p = centre + width[:, None] * rng.standard_normal((n, 3))

    # Wisps: a displacement made of a few random plane-wave modes, stronger with height.
    modes = 6
    kvec = rng.standard_normal((modes, 3)) * 6.0
    direction = rng.standard_normal((modes, 3))
    phi = rng.uniform(0.0, 2.0 * np.pi, modes)
    wave = np.sin(p @ kvec.T + phi)  # (n, modes)
    p += (0.01 + 0.04 * hp)[:, None] * (wave @ direction) / np.sqrt(modes)
    return p.astype(np.float32)


def eg99(n: int = 8_200, rng: np.random.Generator | None = None, text: str = "EG 99", width: float = 2.0) -> np.ndarray:
    """Particles sampled from the inked pixels of ``text`` rendered with Pillow's default font.

    The text lies in the x-y plane (y up), centred at the origin and ``width`` units wide, with a
    small jitter in x, y and a thin Gaussian thickness in z. Anti-aliased edge pixels are sampled in
    proportion to their ink, so strokes keep smooth edges.

    Returns an ``(n, 3)`` float32 array of positions in scene units.
    """
    from PIL import Image, ImageDraw, ImageFont  # only this set needs Pillow

    rng = np.random.default_rng() if rng is None else rng
    font = ImageFont.load_default(size=160)  # TrueType (Aileron) when Pillow has FreeType
    left, top, right, bottom = ImageDraw.Draw(Image.new("L", (1, 1))).textbbox((0, 0), text, font=font)
    pad = 8
    image = Image.new("L", (right - left + 2 * pad, bottom - top + 2 * pad), 0)
    ImageDraw.Draw(image).text((pad - left, pad - top), text, fill=255, font=font)
    if image.height < 64:  # a bitmap fallback font is tiny; upsample it
        image = image.resize((image.width * 8, image.height * 8), Image.LANCZOS)
    ink = np.asarray(image, dtype=np.float64) / 255.0

    rows, cols = np.nonzero(ink > 0.05)
    if rows.size == 0:
        raise RuntimeError(f"rendering {text!r} with Pillow produced no ink")
    weight = ink[rows, cols]
    pick = rng.choice(rows.size, size=n, p=weight / weight.sum())
    # Uniform within the chosen pixel, plus a little Gaussian jitter (in pixels).
    x = cols[pick] + rng.random(n) + 0.35 * rng.standard_normal(n)
    y = rows[pick] + rng.random(n) + 0.35 * rng.standard_normal(n)
    scale = width / (cols.max() + 1 - cols.min())  # inked width -> `width` units
    cx = 0.5 * (cols.min() + cols.max() + 1)
    cy = 0.5 * (rows.min() + rows.max() + 1)
    return np.stack(
        [
            (x - cx) * scale,
            (cy - y) * scale,  # image rows go down; y goes up
            0.025 * rng.standard_normal(n),
        ],
        axis=1,
    ).astype(np.float32)


def steam(n: int = 60_000, rng: np.random.Generator | None = None, wisps: int = 5) -> np.ndarray:
    """Steam rising from a cup of tea: the tea's surface is a disk of radius 0.24 at y = 0.4 (the
    cup of ``scenes/steam_cup.xml``), and the steam climbs about 1.3 units above it.

    Particles leave from points on the disk and, within the first 0.3 units of height, gather
    into a few wisps whose centre lines sway and curl as they rise and drift with a faint breeze
    (+x); each wisp widens with height, and more particles stay low, where the steam is dense.

    Returns an ``(n, 3)`` float32 array of positions in scene units (y up).
    """
    rng = np.random.default_rng() if rng is None else rng
    h = 1.3 * rng.random(n) ** 1.6  # height above the tea, denser near it
    r0 = 0.24 * np.sqrt(rng.random(n))
    a0 = 2.0 * np.pi * rng.random(n)
    start = np.stack([r0 * np.cos(a0), np.zeros(n), r0 * np.sin(a0)], axis=1)
    w = rng.integers(0, wisps, n)
    phase = rng.uniform(0.0, 2.0 * np.pi, (wisps, 2))[w]
    freq = rng.uniform(2.5, 4.5, (wisps, 2))[w]
    base = 0.14 * np.stack([np.cos(phase[:, 0]), np.zeros(n), np.sin(phase[:, 0])], axis=1)
    sway = np.stack(
        [
            0.12 * h * np.sin(freq[:, 0] * h + phase[:, 0]) + 0.18 * h * h,
            h,
            0.12 * h * np.cos(freq[:, 1] * h + phase[:, 1]),
        ],
        axis=1,
    )
    centre = base + sway
    mix = np.minimum(1.0, h / 0.3)[:, None]  # from the disk into the wisps
    width = (0.012 + 0.05 * h)[:, None]
    pts = (1.0 - mix) * (start + np.stack([np.zeros(n), h, np.zeros(n)], axis=1)) + mix * centre
    pts += width * rng.standard_normal((n, 3))
    pts[:, 1] += 0.4
    return pts.astype(np.float32)


def chimney(rng: np.random.Generator | None = None) -> np.ndarray:
    """Smoke from a chimney: frame 0 of ``pm-animate scenes/chimney.xml --sim scenes/chimney.toml
    --dt 1/24``, run here (its one-lifetime pre-roll from an empty gas, a 8x8 render that is
    thrown away). ``rng`` is unused: the simulation draws from the .toml's seed.

    The scene's own particle file is replaced by a one-particle stand-in, so this works when
    ``chimney.npy`` is missing (the run starts empty, ``initial = "none"``, and the .toml sets
    every setting the gas would size).

    Returns an ``(N, 3)`` float32 array of positions in scene units (y up), N about 100 000.
    """
    import tempfile

    from pm_medium.dynamics import State
    from pm_medium.tools.animate import animate

    scenes = Path(__file__).resolve().parent.parent / "scenes"
    with tempfile.TemporaryDirectory() as tmp:
        stand_in = Path(tmp) / "stand_in.npy"
        np.save(stand_in, np.array([[1.0, 2.6, 0.0]], np.float32))
        defines = {"particles": str(stand_in), "res": "8", "spp": "1"}
        run = Path(tmp) / "run"
        animate(
            scenes / "chimney.xml",
            run,
            1,
            1.0 / 24.0,
            sim=scenes / "chimney.toml",
            defines=defines,
            workers=0,
            progress=False,
            preview=False,
        )
        return State.load(run / "states" / "state_00000.npz").positions_f32()


# name -> (generator, stream index); the index is fixed so each set's output is independent of others.
SETS = {
    "spiral": (spiral, 0),
    "smoke_trails": (smoke_trails, 1),
    "eg99": (eg99, 2),
    "steam": (steam, 3),
    "chimney": (chimney, 4),
}


def main(argv: list[str] | None = None) -> None:
    """Command line entry point: write the selected sets and print their counts and bounds."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", choices=sorted(SETS), help="write just this set")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"random seed (default {DEFAULT_SEED})")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    args = parser.parse_args(argv)

    args.out.mkdir(parents=True, exist_ok=True)
    for name, (make, stream) in SETS.items():
        if args.only and name != args.only:
            continue
        points = make(rng=np.random.default_rng([args.seed, stream]))
        assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 3
        assert np.isfinite(points).all()
        path = args.out / f"{name}.npy"
        np.save(path, np.ascontiguousarray(points))
        lo, hi = points.min(axis=0), points.max(axis=0)
        bounds = "  ".join(f"{c} [{a:+.3f}, {b:+.3f}]" for c, a, b in zip("xyz", lo, hi))
        print(f"{name:<13} {len(points):>7} particles  {bounds}  -> {path}")


if __name__ == "__main__":
    main()
