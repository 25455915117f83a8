"""Medium plugins, and the scene's media as integrators and tools look them up."""

from __future__ import annotations


def scene_media(scene, sensor=None) -> list:
    """Every distinct medium a path can be in: shape interiors and exteriors (also of shapes in
    instanced shape groups), the scene's sensors' media and ``sensor``'s (one given to
    ``mi.render`` apart from the scene)."""
    import mitsuba as mi

    found = []
    instanced = False
    for s in scene.shapes():
        found += [s.interior_medium(), s.exterior_medium()]
        instanced |= s.class_name() == "Instance"
    found += [s.get_medium() for s in scene.sensors()]
    if sensor is not None:
        found.append(sensor.get_medium())
    if instanced:  # (a shape group's shapes are not among scene.shapes(); mi.traverse reaches them)
        found += [v[2] for v in mi.traverse(scene).properties.values() if isinstance(v[2], mi.Medium)]
    out = []
    for m in found:
        if m is not None and all(m is not o for o in out):
            out.append(m)
    return out


def particlemap_media(scene) -> list:
    """The scene's ``particlemap`` media (see ``scene_media``)."""
    from .particlemap import medium_class

    cls = medium_class()
    return [m for m in scene_media(scene) if isinstance(m, cls)]


def class_name(obj) -> str:
    """Mitsuba's class name of a plugin object (``HomogeneousMedium``), else the Python type's."""
    name = getattr(obj, "class_name", None)
    return name() if callable(name) else type(obj).__name__


def describe_media(scene) -> str:
    """The scene's media for an error message: ``"HomogeneousMedium 'fog', ..."`` or ``"none"``."""
    return ", ".join(sorted({f"{class_name(m)} '{m.id()}'" for m in scene_media(scene)})) or "none"
