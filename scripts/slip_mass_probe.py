"""A diagnostic, not a benchmark: the executed place of chosen mug upright trials (the recorded predictions, the
pipeline of results/executed/ndf_mug_upright_turns.json) with the mug's mass set to MASS kg for the carry (the
benchmark's, as the original's, is 0.01 kg), to see how much of the fingers' slip the 10 g mass under 50 N pads
explains. MASS 0 leaves it as it is.

    python scripts/slip_mass_probe.py 0.3 0 8 12 57 80 95 1 37
"""
import json, sys, importlib, numpy as np
E = importlib.import_module("taxpose_ndf.evaluate")
import taxpose_ndf.execute as X
mass = float(sys.argv[1]); trials = [int(a) for a in sys.argv[2:]]
orig = X.run_executed_place
def patched(scene, *a, **k):
    if mass > 0:
        scene.p.changeDynamics(scene.object, -1, mass=mass, physicsClientId=scene.cid)
    return orig(scene, *a, **k)
X.run_executed_place = patched
d = json.load(open('/work/main/results/executed/ndf_mug_upright_turns.json'))
s = dict(d['settings']); s.update(workers=1, trials=100)
E._init(s)
for i in trials:
    r = E.run_trial(i)
    e = r['executed']
    turn = (e.get('place_turn') or {}).get('chosen_deg')
    print(i, 'mass', mass, e['kind'], 'slip', round(e.get('slip', -1), 3), 'turn', turn, flush=True)
