"""A diagnostic, not a benchmark: the executed place of chosen mug upright trials (the recorded predictions, the
pipeline of results/executed/ndf_mug_upright_turns.json) with the mug's mass set to MASS kg for the carry (the
benchmark's, as the original's, is 0.01 kg), to see how much of the fingers' slip the 10 g mass under 50 N pads
explains. MASS 0 leaves it as it is. Run from the repository's root:

    python scripts/slip_mass_probe.py 0.3 0 8 12 57 80 95 1 37
"""

from __future__ import annotations

import importlib
import json
import sys


def main(mass: float, trials: list[int]) -> None:
    ev = importlib.import_module("taxpose_ndf.evaluate")
    import taxpose_ndf.execute as execute

    executed_place = execute.run_executed_place

    def heavier(scene, *args, **kwargs):
        if mass > 0:
            scene.p.changeDynamics(scene.object, -1, mass=mass, physicsClientId=scene.cid)
        return executed_place(scene, *args, **kwargs)

    execute.run_executed_place = heavier  # run_trial imports it from the module at each call
    with open("results/executed/ndf_mug_upright_turns.json") as f:
        settings = {**json.load(f)["settings"], "workers": 1, "trials": 100}
    ev._init(settings)
    for i in trials:
        e = ev.run_trial(i)["executed"]
        turn = (e.get("place_turn") or {}).get("chosen_deg")
        print(i, "mass", mass, e["kind"], "slip", round(e.get("slip", -1), 3), "turn", turn, flush=True)
    ev._state.pop("scene").close()


if __name__ == "__main__":
    main(float(sys.argv[1]), [int(a) for a in sys.argv[2:]])
