"""Where the identification policies' picks go: the fingertip centre's offset from the cube when
the policy first closes the fingers, for the episodes that lifted the cube and those that never did.

    python results/table_gpu/2026-12-24/identification_probe/reach.py [PROBE_DIR...]

Reads each probe folder's ``probe_asis.json`` (outcomes, the carry summary's largest rise) and
``trace_asis.npz`` (per step: cube centre ``target_pos``, fingertip centre ``ee_pos``, executed
``action``) beside it; without arguments, this folder's two identification runs.
"""

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
CLOSED_M = 0.01  # a finger command below this (of 0.04 m open) is a closing grasp
LIFT_M = 0.03  # the probe's "lifted": the cube rose this far above its start


def main(dirs):
    runs = ("identification_act_s2a2", "identification_act_wo_spat")
    for folder in [Path(a) for a in dirs] or [HERE / f"probe_{r}" for r in runs]:
        run = folder.name.removeprefix("probe_")
        d = json.loads((folder / "probe_asis.json").read_text())
        t = np.load(folder / "trace_asis.npz")
        rise = np.array([e["max_rise_m"] for e in d["carry"]["episodes"]])
        rec = d["records"]
        succ = np.array([r["success"] for r in rec])
        wrong = np.array([r["outcome"] == "wrong_placement" for r in rec])
        sound = np.array([r["sound_id"] for r in rec])
        lifted = rise >= LIFT_M
        cube0 = t["target_pos"][:, 0]
        finger = t["action"][:, :, 7]
        off, height = [], []
        for i in range(len(rec)):
            was_open = np.maximum.accumulate(finger[i]) > 0.03
            closing = np.nonzero(was_open & (finger[i] < CLOSED_M))[0]
            k = closing[0] if len(closing) else int(np.argmin(np.linalg.norm(
                t["ee_pos"][i, :, :2] - cube0[i, :2], axis=-1)))  # fmt: skip
            off.append(np.linalg.norm(t["ee_pos"][i, k, :2] - cube0[i, :2]))
            height.append(t["ee_pos"][i, k, 2] - cube0[i, 2])
        off, height = np.array(off) * 1000, np.array(height) * 1000
        spread = np.linalg.norm(cube0[:, :2] - cube0[:, :2].mean(0), axis=-1) * 1000
        print(f"{run}: success {succ.sum()}/{len(rec)} (sound A {succ[sound == 0].sum()}/"
              f"{(sound == 0).sum()}, B {succ[sound == 1].sum()}/{(sound == 1).sum()}); "
              f"lifted {lifted.sum()}, of them delivered to the right box {succ[lifted].sum()}, "
              f"wrong box {wrong.sum()}")  # fmt: skip
        for name, m in (("lifted", lifted), ("never lifted", ~lifted)):
            if m.any():
                print(f"  {name:12s} {m.sum():3d}: fingertip offset from the cube at the first "
                      f"closing {np.median(off[m]):.1f} mm median ({np.percentile(off[m], 90):.1f} "
                      f"at 90%), height above its centre {np.median(height[m]):.1f} mm; cube "
                      f"{np.median(spread[m]):.0f} mm from the scenes' mean position")  # fmt: skip


if __name__ == "__main__":
    main(sys.argv[1:])
