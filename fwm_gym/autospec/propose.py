"""A world spec proposed from what an env's frames show (:func:`propose_spec`).

From the :class:`~fwm_gym.autospec.discover.Scene` of a rollout:

* **Crop.** *Confusers* are what would be mistaken for an object: flicker tracks (score
  digits that change, a blinking HUD) and static structures in a moving object's colour (a
  wall in the ball's colour). One that lies wholly on one side of the box every mover stays in
  is cut off from that side, when that removes at most ``max_cut`` of the frame's side; the
  crop is written in pixels of the render.
* **Objects.** Every colour with movers is one object, or as many same-colour instances as it
  shows movers at once (each with its ``at`` point); named after the colour (``red``,
  ``cyan_0``, ``cyan_1``), with the coordinates it moves along.
* **Static objects.** Static structures left inside the crop (walls, bricks, the ground),
  each colour's largest ``max_static`` ones, as :class:`~fwm_gym.world.regions.StaticSpec` boxes.
* **The rest.** ``keep_in_view`` safety (every object's predicted coordinates inside the
  frame), a prompt naming the env and its objects, the spec defaults (``m = 4``, ``k = 10``).

The spec is data, checked by :meth:`WorldSpec.from_dict`; the report says what was found and
what was left out, with warnings where segmentation is ambiguous.
"""

from __future__ import annotations

import re
import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from fwm_gym.autospec.discover import Scene, discover, instance_count, instance_points
from fwm_gym.autospec.rollout import roll, shrink, shrink_factor
from fwm_gym.world.spec import WorldSpec

__all__ = ["propose_spec", "spec_from_scene", "color_name", "DEFAULT_STEPS"]

DEFAULT_STEPS = 200
Box = tuple[int, int, int, int]

_NAMES = {
    "black": (0, 0, 0), "white": (255, 255, 255), "gray": (128, 128, 128), "red": (220, 40, 40), "green": (40, 180, 40),
    "blue": (40, 40, 220), "yellow": (230, 220, 40), "orange": (230, 130, 40), "cyan": (0, 200, 200), "magenta": (200, 40, 200),
    "purple": (120, 50, 180), "brown": (140, 80, 20), "pink": (240, 150, 180), "olive": (128, 128, 0), "navy": (0, 0, 128),
}  # fmt: skip


def color_name(rgb: Sequence[int]) -> str:
    """The nearest of a few plain colour names (an object's default name)."""
    return min(_NAMES, key=lambda n: float(np.linalg.norm(np.subtract(_NAMES[n], rgb, dtype=float))))


def _union(boxes: Sequence[Box]) -> Box:
    b = np.asarray(boxes)
    return int(b[:, 0].min()), int(b[:, 1].min()), int(b[:, 2].max()), int(b[:, 3].max())


def _crop(scene: Scene, shape: tuple[int, int], max_cut: float) -> tuple[Box, list[dict[str, Any]]]:
    """``(top, left, bottom, right)`` of the working frame, and what each cut left out."""
    h, w = shape
    top, left, bottom, right = 0, 0, h, w
    if not scene.movers:
        return (top, left, bottom, right), []
    ux0, uy0, ux1, uy1 = _union([p.box for k in scene.movers for p in k.parts])
    moving = {k.color for k in scene.movers}
    confusers = [("flicker", _union([p.box for p in k.parts]), k.color) for k in scene.flicker]
    confusers += [("static", c.box, c.color) for c in scene.statics if c.color in moving]
    cuts = []
    for kind, (x0, y0, x1, y1), color in confusers:
        options = []  # (fraction of the side removed, side, new edge)
        if y1 <= uy0:
            options.append((y1 / h, "top", y1))
        if y0 >= uy1:
            options.append(((h - y0) / h, "bottom", y0))
        if x1 <= ux0:
            options.append((x1 / w, "left", x1))
        if x0 >= ux1:
            options.append(((w - x0) / w, "right", x0))
        if not options or min(options)[0] > max_cut:
            continue
        frac, side, edge = min(options)
        top, left = (max(top, edge), left) if side == "top" else (top, max(left, edge) if side == "left" else left)
        bottom, right = (min(bottom, edge), right) if side == "bottom" else (bottom, min(right, edge) if side == "right" else right)
        cuts.append({"kind": kind, "color": list(scene.colors[color]), "box": [x0, y0, x1, y1], "side": side})
    return (top, left, bottom, right), cuts


def _inside(box: Box, crop: Box) -> bool:
    x0, y0, x1, y1 = box
    top, left, bottom, right = crop
    return x1 > left and x0 < right and y1 > top and y0 < bottom


def spec_from_scene(
    scene: Scene, shape: tuple[int, int], factor: int, name: str, max_cut: float = 0.25, max_static: int = 4, min_motion: float = 1.5
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The spec's JSON form and the report's findings for a :class:`Scene` of frames of ``shape``
    (working pixels; ``factor`` of the render)."""
    n_frames = len(scene.comps)
    (top, left, bottom, right), cuts = _crop(scene, shape, max_cut)
    objects, found, warnings = [], [], []
    taken: dict[str, int] = {}
    for color in sorted({k.color for k in scene.movers}):
        tracks = [k for k in scene.movers if k.color == color and _inside(_union([p.box for p in k.parts]), (top, left, bottom, right))]
        if not tracks:
            continue
        n = instance_count(scene, color, n_frames)
        points = instance_points(scene, color, n)
        spans = np.max([k.axes_span() for k in tracks], axis=0)
        coords = [a for a, s in zip("xy", spans) if s >= min_motion] or ["x", "y"]
        base = color_name(scene.colors[color])
        taken[base] = taken.get(base, 0) + 1
        base = base if taken[base] == 1 else f"{base}{taken[base]}"
        shown = np.zeros(n_frames, int)
        for k in tracks:
            for p in k.parts:
                shown[p.t] += 1
        for i, (x, y) in enumerate(points):
            obj: dict[str, Any] = {"name": base if n == 1 else f"{base}_{i}", "colors": [list(scene.colors[color])], "coords": coords}
            if n > 1:
                obj["at"] = [round(x - left, 2), round(y - top, 2)]
            objects.append(obj)
        found.append({"names": [o["name"] for o in objects[-n:]], "color": list(scene.colors[color]), "instances": n,
                      "frames_with_all": float((shown >= n).mean()), "span_px": [round(float(s), 1) for s in spans]})  # fmt: skip
        if n > 1 and (shown < n).mean() > 0.05:
            warnings.append(
                f"{base}: {n} objects of one colour, fewer seen apart in {(shown < n).mean():.0%} of the frames "
                "(they touch or one leaves): check the names and 'at' points in the preview"
            )
    if not objects:
        raise ValueError(
            "No moving object found in the frames (every colour stayed where it was): roll more steps, "
            "give actions that move something (actions=...), or write the spec by hand"
        )
    fh, fw = bottom - top, right - left
    if min(fh, fw) < 8:
        raise ValueError(f"The proposed crop leaves a frame of {fh}x{fw} px: too small for a world spec")
    statics = _statics(scene, (top, left, bottom, right), max_static)
    spec = {
        "name": name,
        "frame_size": [fh, fw],
        "background": list(scene.background),
        "objects": objects,
        "static": statics,
        "safety": _keep_in_view(objects),
        "prompt": {"r1": _prompt(name, [o["name"] for o in objects]), "r2": "t={t}: ", "r3": "t={t}: ", "decimals": 1, "action_format": "action={a}"},
        "history": 4,
        "horizon": 10,
        "max_episode_steps": 200,
        "max_step_fraction": 0.25,
    }
    full = (top, left, bottom, right) == (0, 0, *shape)
    if not full or factor > 1:
        spec["crop"] = [top * factor, left * factor, bottom * factor, right * factor]
    report = {"objects": found, "cuts": cuts, "static": len(statics), "left_out_flicker": len(scene.flicker), "warnings": warnings}
    return spec, report


def _statics(scene: Scene, crop: Box, limit: int) -> list[dict[str, Any]]:
    top, left, bottom, right = crop
    out: list[dict[str, Any]] = []
    per_color: dict[int, int] = {}
    names: dict[str, int] = {}
    for c in sorted(scene.statics, key=lambda c: -c.area):
        if not _inside(c.box, crop) or per_color.get(c.color, 0) >= limit:
            continue
        per_color[c.color] = per_color.get(c.color, 0) + 1
        x0, y0, x1, y1 = c.box
        box = [max(x0 - 1, left) - left, max(y0 - 1, top) - top, min(x1 + 1, right) - left, min(y1 + 1, bottom) - top]
        base = f"static_{color_name(scene.colors[c.color])}"
        names[base] = names.get(base, -1) + 1
        out.append({"name": f"{base}_{names[base]}", "colors": [list(scene.colors[c.color])], "box": box})
    return out


def _keep_in_view(objects: list[dict[str, Any]]) -> dict[str, Any]:
    preds = [{"kind": "coord_range", "params": {"object": o["name"], "axis": a, "low": 0.0, "high": 1.0}} for o in objects for a in o["coords"]]
    return {"kind": "all_of", "params": {"predicates": preds}}


def _prompt(name: str, objects: list[str]) -> str:
    return (
        f"A camera films the {name} environment. Each line below is one video frame: the pixel centroid of each object "
        f"({', '.join(objects)}; x grows to the right, y grows downwards) and the action applied at that frame. "
        "The motion is smooth, so each line continues the trend of the lines before it.\n"
    )


def spec_name(env: gym.Env, env_id: str | None) -> str:
    """A spec name from the env id (``ALE/Pong-v5`` -> ``ale_pong_v5``)."""
    raw = env_id or (env.spec.id if env.spec is not None else type(env.unwrapped).__name__)
    text = re.sub(r"[^a-z0-9]+", "_", raw.lower()).strip("_") or "world"
    return text if text[0].isalpha() else f"env_{text}"


def propose_spec(
    env: gym.Env, steps: int = DEFAULT_STEPS, seed: int = 0, actions: Sequence[Any] | None = None, env_id: str | None = None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Propose a world spec for ``env`` from ``steps`` frames under random (seeded) or given actions.

    Returns:
        The spec's JSON form (it loads with :meth:`WorldSpec.from_dict`) and a report: what was
        found (objects, instances, how often they were all seen apart, the crop's cuts), the
        frames (``report["frames"]``, the working-size frames cropped, for a preview), warnings
        and the seconds it took.
    """
    start = time.perf_counter()
    rollout = roll(env, steps, seed, actions)
    factor = shrink_factor(rollout.frames[0].shape)
    work = shrink(rollout.frames, factor)
    scene = discover(work)
    spec, report = spec_from_scene(scene, work.shape[1:3], factor, spec_name(env, env_id))
    WorldSpec.from_dict(spec)  # a proposal that does not load is a bug here, not the user's to find
    top, left = (spec["crop"][0] // factor, spec["crop"][1] // factor) if "crop" in spec else (0, 0)
    fh, fw = spec["frame_size"]
    report.update(
        env_id=env_id or spec["name"],
        steps=steps,
        seed=seed,
        render_size=list(rollout.frames[0].shape[:2]),
        shrink=factor,
        episodes=len(rollout.starts),
        seconds=round(time.perf_counter() - start, 2),
        frames=work[:, top : top + fh, left : left + fw],
    )
    return spec, report
