"""The ICP variants of pose_variants_a.json, each noise preset's validation with some settings
changed: PYTHONPATH=. python pose_variants.py RES OUT.json (pose_variants_b.json came from
this script with the variants named in it, run against a degenerate-direction switch in
icp.point_to_plane_step that was tried and not kept)."""

import dataclasses
import json
import sys

from contactjax.config import depth_noise_preset, perception_preset
from contactjax.perception.validate import validate, validation_config

ACCURATE = {"point_weight": 0.0, "normal_agree_deg": 10.0, "normal_min_quadrants": 2}
VARIANTS = {
    "none:old": ("none", {}),
    "none:pw0_a10_q2": ("none", ACCURATE),
    "none:pw0.005_a10_q2": ("none", {**ACCURATE, "point_weight": 0.005}),
    "kinect:old": ("kinect", {}),
    "kinect:pw0_a20_q2": ("kinect", {"point_weight": 0.0, "normal_min_quadrants": 2}),
    "kinect:pw0.005_a20_q2": ("kinect", {"point_weight": 0.005, "normal_min_quadrants": 2}),
}


def main(res: int, out: str) -> None:
    config = validation_config("small", res)
    results = {}
    for name, (noise, over) in VARIANTS.items():
        pcfg = dataclasses.replace(perception_preset(noise), **over)
        results[name] = validate(config, pcfg, depth_noise_preset(noise), config.data.n_traj, 0)
        results[name]["settings"] = over
        print(name, results[name]["flow_epe_px"], results[name]["pose_mm"],
              results[name]["pose_deg"], flush=True)
        with open(out, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[2])
