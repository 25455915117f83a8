"""Voxelise a particle-map density into Mitsuba's ``heterogeneous`` + ``gridvolume`` medium.

This is the texture-based approach the paper compares against (its Figure 1, left), and the
reference our renders are checked against: the same eq. 4 density sampled on a grid.
"""
from __future__ import annotations

import os
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import mitsuba as mi
import numpy as np

from ..density import ParticleDensity


def voxelise(density: ParticleDensity, resolution: int, bbox=None, chunk: int = 1 << 20):
    """Eq. 4 sampled at the centres of a grid over ``bbox`` (default: the density's box).

    Args:
        density: the ``ParticleDensity`` to sample.
        resolution: cells along the box's longest axis (others in proportion, >= 1).
        bbox: ``mi.ScalarBoundingBox3f`` to cover, world units.
        chunk: query points per kernel launch (bounds memory).

    Returns:
        (grid, bbox, seconds): grid is numpy (z, y, x) float32 of rho in [0, 1], the layout
        ``mi.VolumeGrid`` takes; cell centres sit where Mitsuba's trilinear lookup puts samples.
    """
    t0 = time.perf_counter()
    bbox = bbox or density.bbox
    lo = np.asarray(bbox.min, np.float64)
    ext = np.asarray(bbox.extents(), np.float64)
    res = np.maximum(1, np.ceil(resolution * ext / ext.max()).astype(int))
    rx, ry, rz = (int(v) for v in res)
    n = rx * ry * rz
    out = np.empty(n, np.float32)
    for s in range(0, n, chunk):  # one kernel per chunk, not per voxel
        i = np.arange(s, min(n, s + chunk))
        x, y, z = i % rx, (i // rx) % ry, i // (rx * ry)
        p = lo + (np.stack([x, y, z], 1) + 0.5) * (ext / res)
        p = p.astype(np.float32)
        out[s:s + len(i)] = np.asarray(density.eval(mi.Point3f(p[:, 0], p[:, 1], p[:, 2])))
    return out.reshape(rz, ry, rx), bbox, time.perf_counter() - t0


def grid_medium_dict(grid: np.ndarray, bbox, scale: float, albedo=0.75, phase=None,
                     filter_type: str = "trilinear") -> dict:
    """A ``heterogeneous`` medium dict whose ``gridvolume`` holds ``grid`` over ``bbox``."""
    lo = mi.ScalarPoint3f(bbox.min)
    to_world = mi.ScalarTransform4f().translate(lo).scale(mi.ScalarVector3f(bbox.extents()))
    d = {"type": "heterogeneous", "scale": float(scale),
         "albedo": albedo if isinstance(albedo, (int, float)) else {"type": "rgb", "value": list(albedo)},
         "sigma_t": {"type": "gridvolume", "grid": mi.VolumeGrid(np.ascontiguousarray(grid)[..., None]),
                     "to_world": to_world, "filter_type": filter_type}}
    if phase is not None:
        d["phase"] = phase
    return d


def write_vol(path, grid: np.ndarray, bbox) -> None:
    """Write ``grid`` ((z, y, x) float32) as a Mitsuba .vol file (version 3, float32, 1 channel)."""
    rz, ry, rx = grid.shape
    header = (b"VOL" + bytes([3]) + np.array([1, rx, ry, rz, 1], "<i4").tobytes()
              + np.array(list(bbox.min) + list(bbox.max), "<f4").tobytes())
    with open(path, "wb") as f:
        f.write(header)
        f.write(np.ascontiguousarray(grid, "<f4").tobytes())


def write_grid_scene(scene_xml, out_xml, resolution: int, *, vol_path=None, defines=None):
    """Write a copy of a scene file whose ``particlemap`` medium is voxelised into ``gridvolume``.

    Loads ``scene_xml`` with Mitsuba (current variant, ``pm_medium.register()`` done) and
    ``defines``, samples its particlemap medium's density with ``voxelise(medium.density,
    resolution)``, writes that grid with ``write_vol`` and writes ``out_xml``: the same scene with
    the ``<medium type="particlemap">`` element replaced in place by

    .. code-block:: xml

        <medium type="heterogeneous" id="(same id)">
            <float name="scale" value="(the loaded medium's scale)"/>
            <rgb name="albedo" value="(its albedo)"/>
            <volume name="sigma_t" type="gridvolume">
                <string name="filename" value="(vol_path, relative to out_xml)"/>
                <transform name="to_world"> (unit cube -> density box) </transform>
            </volume>
            (the particlemap's nested phase function and sample_emitters, copied)
        </medium>

    Mitsuba's gridvolume always spans the unit cube in its local space and ignores the bounding
    box stored in a .vol file unless ``use_grid_bbox`` is set, so the grid is placed by
    ``to_world`` alone: scale by the box's extents, then translate to its minimum corner (as
    ``grid_medium_dict`` does). The .vol header carries the same box, for other readers.

    The density is baked in: eq. 4's parameters (``k2``, ``neighbors``, ``w1``, the particles and
    their ``to_world``) no longer act on the written scene. So ``defines`` become the written
    scene's ``<default>`` values (added where the scene has none): ``out_xml`` loaded without
    parameters is the configuration that was voxelised, and other values (``res``, ``spp``,
    ``integrator``) can still be passed at load time; passing one that only the particlemap used
    (``k2``, say) is an error there (Mitsuba reports unused parameters), not silently ignored.
    When ``out_xml`` sits in another directory, a ``<path>`` to ``scene_xml``'s directory is added
    so its other relative file names resolve.

    Units: ``scale`` stays the extinction per unit density (sigma_t = scale * rho, inverse world
    units); the grid holds rho, dimensionless in [0, 1]; the box and the transform are in world
    units.

    Args:
        scene_xml: path of the Mitsuba scene file; it must hold exactly one particlemap medium.
        out_xml: path of the scene file to write (parent directories are created).
        resolution: grid cells along the density box's longest axis (others in proportion).
        vol_path: path of the grid file; default ``out_xml`` with the suffix ``.vol``.
        defines: scene parameters, name -> value (``str()`` is applied), as ``mi.load_file``
            takes them; default none.

    Returns:
        ``(grid, bbox)``: grid is numpy (z, y, x) float32 of rho in [0, 1], exactly as written to
        ``vol_path``; bbox is the ``mi.ScalarBoundingBox3f`` (world units) the grid spans.
    """
    scene_xml, out_xml = Path(scene_xml), Path(out_xml)
    vol_path = out_xml.with_suffix(".vol") if vol_path is None else Path(vol_path)
    defines = {k: str(v) for k, v in (defines or {}).items()}

    tree = ET.parse(scene_xml, ET.XMLParser(target=ET.TreeBuilder(insert_comments=True)))
    root = tree.getroot()
    parent = {child: p for p in root.iter() for child in p}
    elems = [e for e in root.iter("medium") if e.get("type") == "particlemap"]
    media = _particlemap_media(mi.load_file(str(scene_xml), **defines))
    if len(elems) != 1 or len(media) != 1:
        raise ValueError(f"{scene_xml}: write_grid_scene needs exactly one particlemap medium "
                         f"(found {len(elems)} in the XML, {len(media)} loaded)")
    old, medium = elems[0], media[0]

    grid, bbox, _ = voxelise(medium.density, resolution)
    vol_path.parent.mkdir(parents=True, exist_ok=True)
    write_vol(vol_path, grid, bbox)

    new = ET.Element("medium", {"type": "heterogeneous",
                                **{k: old.get(k) for k in ("id", "name") if old.get(k) is not None}})
    ET.SubElement(new, "float", name="scale", value=repr(float(medium.scale[0])))
    albedo = [float(a) for a in np.asarray(medium.albedo, np.float64).ravel()]
    if len(albedo) == 3 and "rgb" in mi.variant():
        ET.SubElement(new, "rgb", name="albedo", value=", ".join(map(repr, albedo)))
    else:
        ET.SubElement(new, "float", name="albedo", value=repr(albedo[0]))
    vol = ET.SubElement(new, "volume", name="sigma_t", type="gridvolume")
    rel = os.path.relpath(vol_path.resolve(), out_xml.resolve().parent)
    ET.SubElement(vol, "string", name="filename", value=Path(rel).as_posix())
    xf = ET.SubElement(vol, "transform", name="to_world")
    xyz = ("x", "y", "z")
    ET.SubElement(xf, "scale", {a: repr(float(v)) for a, v in zip(xyz, bbox.extents())})
    ET.SubElement(xf, "translate", {a: repr(float(v)) for a, v in zip(xyz, bbox.min)})
    for child in old:  # the phase function (nested or a reference) and emitter sampling carry over
        if child.tag == "phase" or child.get("name") in ("phase", "sample_emitters"):
            new.append(child)

    up = parent[old]
    i = list(up).index(old)
    up.remove(old)
    up.insert(i, new)

    defaults = {e.get("name"): e for e in root.findall("default")}
    for k, v in reversed(list(defines.items())):
        if k in defaults:
            defaults[k].set("value", v)
        else:
            root.insert(0, ET.Element("default", name=k, value=v))
    if out_xml.resolve().parent != scene_xml.resolve().parent:
        root.insert(0, ET.Element("path", value=str(scene_xml.resolve().parent)))
    root.insert(0, ET.Comment(f" {scene_xml.name} with its particlemap medium voxelised by "
                              f"pm_medium.tools.voxelise.write_grid_scene: {'x'.join(map(str, grid.shape[::-1]))} "
                              f"cells in {vol_path.name} "))
    ET.indent(root, space="    ")

    out_xml.parent.mkdir(parents=True, exist_ok=True)
    tree.write(out_xml, encoding="utf-8", xml_declaration=True)
    return grid, bbox


def _particlemap_media(scene) -> list:
    """The distinct particlemap media of a loaded scene (shape interiors/exteriors, sensors)."""
    found = {}
    for m in ([s.interior_medium() for s in scene.shapes()] + [s.exterior_medium() for s in scene.shapes()]
              + [s.get_medium() for s in scene.sensors()]):
        if m is not None and hasattr(m, "density"):
            found.setdefault(m.id(), m)
    return list(found.values())
