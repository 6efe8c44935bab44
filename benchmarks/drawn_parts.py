"""Does every part of a scene reach the picture? Spec parts against the visual shapes pybullet built.

pybullet keeps at most :func:`hiem_envs.sim.bullet.max_shapes_per_array` shapes per
``createVisualShapeArray`` and silently drops the rest; ``BulletScene`` chunks bodies at that limit
and refuses a truncated body. This counts, per scene, the parts of the spec and the visual shapes
the client holds, for the presets, the generated houses ``0..N-1`` and the largest house the
generator makes (8 rooms), and reports the largest body count and part count seen.

Run:  python benchmarks/drawn_parts.py [--seeds 40] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from hiem_envs.scenes import PRESETS, generate_scene
from hiem_envs.scenes.presets import resolve_scene
from hiem_envs.scenes.spec import SceneSpec
from hiem_envs.sim.bullet import BulletScene, Camera, max_shapes_per_array


def count(spec: SceneSpec) -> dict[str, Any]:
    """Parts of ``spec``, visual shapes built and bodies.

    :param spec: the scene
    """
    sim = BulletScene(spec, Camera(resolution=16))
    try:
        parts = sum(len(o.parts) for o in spec.objects)
        return {"scene": spec.name, "parts": parts, "shapes": sim.n_visual_shapes, "bodies": len(sim._bodies)}
    finally:
        sim.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=40, help="generated houses 0..N-1 (default 40)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows to this JSON file")
    args = ap.parse_args()
    t0 = time.perf_counter()
    specs = [resolve_scene(name) for name in PRESETS] + [resolve_scene(s) for s in range(args.seeds)]
    specs.append(generate_scene(0, n_rooms=8, name="largest-8-rooms"))
    rows = [count(s) for s in specs]
    bad = [r for r in rows if r["parts"] != r["shapes"]]
    print(f"pybullet keeps {max_shapes_per_array()} shapes per createVisualShapeArray")
    print(f"{len(rows) - len(bad)}/{len(rows)} scenes draw every part; mismatches: {bad or 'none'}")
    big = max(rows, key=lambda r: r["parts"])
    print(f"largest: {big['scene']}, {big['parts']} parts in {big['bodies']} bodies ({time.perf_counter() - t0:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
