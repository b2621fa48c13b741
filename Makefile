# taxpose: common jobs. `make help` lists them.
PYTHON ?= python
DATA ?= data/train.h5
OUT ?= runs/default
MODEL ?= $(OUT)/model.pt
ACTION ?= action.ply
ANCHOR ?= anchor.ply
POSE ?= pose.json
SET ?=

.PHONY: help install test demo bench train predict reproduce-ndf reproduce-partnet clean

help:
	@echo "make install                         install taxpose (CPU torch 2.13.0) and test tools"
	@echo "make demo                            the main job: install, a small mug-hanging set, 5 benchmark"
	@echo "                                     trials with the shipped models, a table and pictures"
	@echo "make test                            run the test suite (~1.5 min on 2 cores)"
	@echo "make reproduce-ndf                   NDF mug: demos, embeddings, both models (~70 min), 100-trial evals"
	@echo "make reproduce-partnet               PartNet-Mobility: data, TAX-Pose GC (~35 min), Table 9 errors"
	@echo "make bench                           time planning, a training step and a prediction (fp32, bf16)"
	@echo "make train DATA=x.h5 OUT=runs/x      train a model (SET='--set train.steps=100')"
	@echo "make predict ACTION=a.ply ANCHOR=b.ply MODEL=m.pt POSE=pose.json"

install:
	$(PYTHON) -m pip install -q torch==2.13.0
	$(PYTHON) -m pip install -q -e ".[test]"

test:
	$(PYTHON) -m pytest -q

# The main job on a built-in default: a fresh mug-hanging set on unseen mugs (3 physics-checked demos),
# then 5 trials of the NDF benchmark with the shipped grasp and place models: a Rich table,
# results.json and a picture per trial (like the paper's Figure 9) in $(DEMO)/.
DEMO ?= runs/demo
demo: install
	taxpose data generate ndf --object mug --phase place --split test -n 3 --seed 7 -o $(DEMO)/mug_place.h5
	taxpose data info $(DEMO)/mug_place.h5
	taxpose eval ndf --object mug --pose upright --trials 5 --seed 7 --render $(DEMO)/render -o $(DEMO)/results.json

# planning speed first, so the last line is the model's `bench: train_step_s=... infer_ms=... peak_rss_mb=...`
bench:
	$(PYTHON) -m taxpose_cli.bench_plan
	$(PYTHON) -m taxpose_cli.bench

# Pipeline targets: files are targets, so `make` redoes only what is out of date; a run directory that
# holds a checkpoint is resumed ($(call resume,DIR)).
resume = $(if $(wildcard $(1)/checkpoints/last.pt),--resume,)
train: $(MODEL)
$(MODEL): $(DATA)
	taxpose train $(DATA) -o $(OUT) $(SET) $(call resume,$(OUT))

predict: $(POSE)
$(POSE): $(ACTION) $(ANCHOR) $(MODEL)
	taxpose predict $(ACTION) $(ANCHOR) -m $(MODEL) -o $(POSE)

# NDF mug (Table 8 and Table 7): 10 training demos per phase, 8 validation demos on the unseen test mugs,
# SE(3)-invariant embeddings pretrained per category (App. E.2: mug on its 102 training instances, rack and
# gripper on the test-time instance), a model per phase from them at the budget settings below (512 points
# per object, 3000 steps: ~70 min each on 2 cores, two at once), the shipped float16 copies, 100-trial
# evaluations upright and arbitrary; and the same models trained from scratch for 1000 steps, drawn
# against the pretrained ones (results/pretrain_curves_<phase>.png).
NDF_SET ?= --set sample.num_points=512 --set train.steps=3000 --set train.checkpoint_every=100 \
	--set train.val_every=250 --set train.val_samples=16
PRE_SET ?= --set train.num_points=512
NDF_RESULTS = results/ndf_mug_upright.json results/ndf_mug_arbitrary.json \
	results/pretrain_curves_place.png results/pretrain_curves_grasp.png
reproduce-ndf: $(NDF_RESULTS)
.SECONDARY:  # keep the datasets, embeddings, runs and models made on the way

data/ndf/mug_%_val.h5:
	taxpose data generate ndf --object mug --phase $* --split test -n 8 --seed 1 -o $@
data/ndf/mug_%.h5:
	taxpose data generate ndf --object mug --phase $* -n 10 --seed 0 -o $@
data/emb/mug.pt:
	taxpose pretrain --category mug -o $@ $(PRE_SET) --set train.steps=1500
data/emb/%.pt:
	taxpose pretrain --category $* -o $@ $(PRE_SET) --set train.steps=500
# action and anchor embeddings of each phase: place = mug on rack, grasp = gripper on mug
PRE_place = --pretrained-action data/emb/mug.pt --pretrained-anchor data/emb/rack.pt
PRE_grasp = --pretrained-action data/emb/gripper.pt --pretrained-anchor data/emb/mug.pt
runs/mug_place/model.pt: data/emb/mug.pt data/emb/rack.pt
runs/mug_grasp/model.pt: data/emb/gripper.pt data/emb/mug.pt
runs/mug_%/model.pt: data/ndf/mug_%.h5 data/ndf/mug_%_val.h5
	taxpose train data/ndf/mug_$*.h5 --val data/ndf/mug_$*_val.h5 -o runs/mug_$* $(NDF_SET) $(PRE_$*) \
	$(call resume,runs/mug_$*)
runs/mug_%_scratch/model.pt: data/ndf/mug_%.h5 data/ndf/mug_%_val.h5
	taxpose train data/ndf/mug_$*.h5 --val data/ndf/mug_$*_val.h5 -o runs/mug_$*_scratch $(NDF_SET) \
	--set train.steps=1000 $(call resume,runs/mug_$*_scratch)
results/pretrain_curves_%.png: runs/mug_%/model.pt runs/mug_%_scratch/model.pt
	$(PYTHON) -m taxpose_cli.curves "from scratch=runs/mug_$*_scratch" "pretrained embeddings=runs/mug_$*" \
	--max-step 1000 --title "ndf.mug_$*: validation on unseen mugs" -o $@ --json results/pretrain_curves_$*.json
data/models/ndf_mug_%.pt: runs/mug_%/model.pt
	taxpose export $< -o $@
results/ndf_mug_%.json: data/models/ndf_mug_grasp.pt data/models/ndf_mug_place.pt
	taxpose eval ndf --object mug --pose $* --trials 100 --seed 0 --workers 2 -o $@

# PartNet-Mobility (Table 9): 1000 training pairs over the seen instances and every well-defined goal,
# 280 test pairs on the unseen ones, TAX-Pose GC at the budget settings below (batch 8, 1024 anchor points
# instead of 16 and 1800), and E_R / E_t per category and goal in Table 9's averaging.
PN_SET ?= --set train.batch_size=8 --set sample.anchor_points=1024 --set train.steps=1500 \
	--set train.checkpoint_every=100 --set train.val_every=500 --set train.val_samples=16
reproduce-partnet: results/partnet_gc.json
data/partnet/all.h5:
	taxpose data generate partnet --goal all -n 1000 --seed 0 -o $@
data/partnet/all_test.h5:
	taxpose data generate partnet --goal all -n 280 --split test --seed 1 -o $@
runs/partnet_gc/model.pt: data/partnet/all.h5
	taxpose train $< -o runs/partnet_gc $(PN_SET) $(call resume,runs/partnet_gc)
results/partnet_gc.json: runs/partnet_gc/model.pt data/partnet/all_test.h5
	taxpose eval partnet -m $< --data data/partnet/all_test.h5 -o $@

clean:
	rm -rf .pytest_cache build *.egg-info
