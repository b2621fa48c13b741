# taxpose: common jobs. `make help` lists them.
PYTHON ?= python
DATA ?= data/train.h5
OUT ?= runs/default
MODEL ?= $(OUT)/model.pt
ACTION ?= action.ply
ANCHOR ?= anchor.ply
POSE ?= pose.json
SET ?=

.PHONY: help install system-deps test check-fresh demo bench bench-gpu train predict reproduce-ndf table8-executed carry-val reproduce-ablations reproduce-partnet clean

help:
	@echo "make install                         install taxpose (CPU torch 2.13.0), the Debian package libusb-1.0-0"
	@echo "                                     (as root; otherwise it says what to run) and test tools"
	@echo "make demo                            the main job: install, a small mug-hanging set, 5 benchmark"
	@echo "                                     trials with the shipped models, a table and pictures"
	@echo "make test                            install, then run the test suite (~10 min on 2 cores)"
	@echo "make check-fresh                     a clone, a fresh venv: make demo, predict on PLY/PCD/XYZ, a"
	@echo "                                     2-step train, then the wheel in a second venv (~4 min)"
	@echo "make reproduce-ndf                   NDF mug, bowl, bottle: demos, embeddings, grasp and place models"
	@echo "                                     (~25 min each alone, ~40-60 two at once), int8 exports, 100-trial"
	@echo "                                     evals, Table 7's curves (~4 h on 2 cores)"
	@echo "make table8-executed                 Table 8: the recorded predictions replayed with today's defaults"
	@echo "                                     (the grasp's twins, the executed place), all six cells (6-20 min each)"
	@echo "make reproduce-ablations             Tables 5-7 on mug place: a run per ablated setting (the shipped recipe,"
	@echo "                                     ~40 min each two at once with AMX bf16), 100 upright trials each, curves (~8 h)"
	@echo "make reproduce-partnet               PartNet-Mobility: data, TAX-Pose GC, per goal, Goal Flow, Table 9"
	@echo "                                     errors (~2 h on 2 cores)"
	@echo "make bench                           time planning, a training step and a prediction (fp32, bf16), their kernel floor"
	@echo "make bench-gpu                       on a GPU machine (~10 min on one H100): install what is missing, the model"
	@echo "                                     tests on cuda, bench's timings, mug place trained 500 steps; one summary line"
	@echo "                                     (SMALL=1: the CPU form CI runs, under a minute)"
	@echo "make train DATA=x.h5 OUT=runs/x      train a model (SET='--set train.steps=100')"
	@echo "make predict ACTION=a.ply ANCHOR=b.ply MODEL=m.pt POSE=pose.json"

# system-deps first: as root with apt-get it installs the Debian package open3d needs (libusb-1.0-0);
# otherwise one line names the package and the command, and nothing else runs (SYSTEM_DEPS=skip: go on).
install: system-deps
	$(PYTHON) -m pip install -q torch==2.13.0
	$(PYTHON) -m pip install -q -e ".[test]"

system-deps:
	@sh scripts/system_deps.sh

# The suite on every core, one process a core and one torch thread a process (the CLI tests' subprocesses
# inherit it): 10-13 min on 2 cores without AMX, where one process took 34 (beside an evaluation).
TEST_WORKERS ?= auto
test: install
	OMP_NUM_THREADS=1 $(PYTHON) -m pytest -q -n $(TEST_WORKERS)

check-fresh:
	PYTHON=$(PYTHON) bash scripts/check_fresh.sh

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

# the GPU check (scripts/gpu_check.sh, taxpose_cli/gpu_check.py); SMALL=1 runs its CPU-sized form
bench-gpu:
	PYTHON=$(PYTHON) bash scripts/gpu_check.sh $(if $(SMALL),--small,)

# Pipeline targets: files are targets, so `make` redoes only what is out of date; a run directory that
# holds a checkpoint is resumed ($(call resume,DIR)).
resume = $(if $(wildcard $(1)/checkpoints/last.pt),--resume,)
train: $(MODEL)
$(MODEL): $(DATA)
	taxpose train $(DATA) -o $(OUT) $(SET) $(call resume,$(OUT))

predict: $(POSE)
$(POSE): $(ACTION) $(ANCHOR) $(MODEL)
	taxpose predict $(ACTION) $(ANCHOR) -m $(MODEL) -o $(POSE)

# NDF (Table 8 and Table 7): per object and phase 10 training demos, 8 validation demos on the validation
# instances (their own region of the object families, disjoint from the test instances: `taxpose data objects
# ndf`); SE(3)-invariant embeddings pretrained per category (App. E.2: an object on its training instances,
# rack, slab and gripper on the test-time instance); a model per phase with the NDF tasks' default recipe
# (plugins/taxpose_ndf: 512 points, one-cycle 5e-4, 1500 steps, grasp anchors tilted up to 150 deg; ~25 min
# alone on 2 cores, ~40 min two at once), the shipped int8 copies (data/models/), 100-trial evaluations
# upright and arbitrary with them; and the mug models trained from scratch for 1000 steps, drawn against the
# pretrained ones (results/pretrain_curves_<phase>.png, measured with the earlier recipe: NDF_CURVE_SET).
# `OMP_NUM_THREADS=1 make -j2 reproduce-ndf` trains two at once.
NDF_SET ?=
# the shipped mug place model is the issue-20 comparison's one-cycle run, whose schedule ends at step 1200
NDF_STEPS_mug_place ?= 1200
NDF_CURVE_SET ?= --set train.lr_schedule=constant --set train.lr=1e-4 --set train.grad_clip=0 \
	--set train.val_every=250
PRE_SET ?= --set train.num_points=512
NDF_OBJECTS = mug bowl bottle
NDF_RESULTS = $(foreach o,$(NDF_OBJECTS),results/ndf_$(o)_upright.json results/ndf_$(o)_arbitrary.json) \
	results/pretrain_curves_place.png results/pretrain_curves_grasp.png
reproduce-ndf: $(NDF_RESULTS)
.SECONDARY:  # keep the datasets, embeddings, runs and models made on the way

# names: data/ndf/<object>_<phase>.h5, runs/<object>_<phase>/; obj = the object of a stem like bowl_grasp
obj = $(word 1,$(subst _, ,$(1)))
phase = $(word 2,$(subst _, ,$(1)))
ANCHOR_mug = rack
ANCHOR_bowl = slab
ANCHOR_bottle = slab
data/ndf/%_val.h5:
	taxpose data generate ndf --object $(call obj,$*) --phase $(call phase,$*) --split val -n 8 --seed 1 -o $@
data/ndf/%.h5:
	taxpose data generate ndf --object $(call obj,$*) --phase $(call phase,$*) -n 10 --seed 0 -o $@
data/emb/mug.pt:
	taxpose pretrain --category mug -o $@ $(PRE_SET) --set train.steps=1000
data/emb/%.pt:
	taxpose pretrain --category $* -o $@ $(PRE_SET) --set train.steps=500
# action and anchor embeddings of each phase: place = object on its rack or slab, grasp = gripper on object
pre_place = --pretrained-action data/emb/$(1).pt --pretrained-anchor data/emb/$(ANCHOR_$(1)).pt
pre_grasp = --pretrained-action data/emb/gripper.pt --pretrained-anchor data/emb/$(1).pt
# the evaluated models are the shipped int8 copies
ndf_model = data/models/ndf_$(1)_$(2).pt
data/models/ndf_%.pt: runs/%/model.pt
	taxpose export $< -o $@ --weights int8
define ndf_rules
runs/$(1)_place/model.pt: data/emb/$(1).pt data/emb/$(ANCHOR_$(1)).pt
runs/$(1)_grasp/model.pt: data/emb/gripper.pt data/emb/$(1).pt
results/ndf_$(1)_%.json: $(call ndf_model,$(1),grasp) $(call ndf_model,$(1),place)
	taxpose eval ndf --object $(1) --pose $$* --trials 100 --seed 0 --workers 2 \
	--grasp-model $(call ndf_model,$(1),grasp) --place-model $(call ndf_model,$(1),place) -o $$@
endef
$(foreach o,$(NDF_OBJECTS),$(eval $(call ndf_rules,$(o))))
# the executed place run again on the recorded predictions of results/ndf_<object>_<pose>.json (issue 19: a
# change to the pipeline measured on fixed poses, no model run). No prerequisite: the recorded predictions are
# replayed as they are, never remade because a model's inputs are newer (`make reproduce-ndf` remakes them)
# (Table 8's Overall_mp: the default hold, the fingers alone, without and with the place's turns about the peg;
# the constraint hold and the grasp twins were measured with the earlier release check, the table solid, and
# --release-table solid remakes them as committed; the files before the guarded place and the slab's turns became
# the default, on 2026-12-17, were made without them, and --no-guarded-place --no-slab-turns remake them so; the
# files before the grasp's twins became the default, in session 21, likewise with --no-grasp-twins)
results/executed/ndf_%_friction.json:
	taxpose eval ndf --object $(call obj,$*) --pose $(call phase,$*) --trials 100 --seed 0 --workers 2 \
	--replay results/ndf_$*.json --hold friction --no-place-turns --no-guarded-place --no-slab-turns --no-grasp-twins -o $@
results/executed/ndf_%_constraint.json:
	taxpose eval ndf --object $(call obj,$*) --pose $(call phase,$*) --trials 100 --seed 0 --workers 2 \
	--replay results/ndf_$*.json --hold constraint --no-place-turns --release-table solid \
	--no-guarded-place --no-slab-turns --no-grasp-twins -o $@
# ... and with the grasp chosen among its twins (the flip; a bottle's spins about its fitted axis), the fingers alone
results/executed/ndf_%_twins.json:
	taxpose eval ndf --object $(call obj,$*) --pose $(call phase,$*) --trials 100 --seed 0 --workers 2 \
	--replay results/ndf_$*.json --hold friction --grasp-twins --no-place-turns --release-table solid \
	--no-guarded-place --no-slab-turns -o $@
# ... and with the mug's place turned about the peg where the arm cannot carry it to the prediction (the rack)
results/executed/ndf_%_turns.json:
	taxpose eval ndf --object $(call obj,$*) --pose $(call phase,$*) --trials 100 --seed 0 --workers 2 \
	--replay results/ndf_$*.json --hold friction --place-turns --no-guarded-place --no-slab-turns --no-grasp-twins -o $@
# ... and the same with the manufacturer's finger model (franka_description's flat rubber tips) for the whole trial
results/executed/ndf_%_turns_franka.json:
	taxpose eval ndf --object $(call obj,$*) --pose $(call phase,$*) --trials 100 --seed 0 --workers 2 \
	--replay results/ndf_$*.json --hold friction --place-turns --fingers franka --no-guarded-place --no-slab-turns --no-grasp-twins -o $@
# ... and the same with the fingers squeezing 5 N, not the grasp's 50, while carrying (slip_diagnosis item 8)
results/executed/ndf_%_turns_grip5.json:
	taxpose eval ndf --object $(call obj,$*) --pose $(call phase,$*) --trials 100 --seed 0 --workers 2 \
	--replay results/ndf_$*.json --hold friction --place-turns --carry-grip 5 --no-guarded-place --no-slab-turns --no-grasp-twins -o $@
NDF_CELLS = $(foreach o,$(NDF_OBJECTS),$(o)_upright $(o)_arbitrary)
# Table 8 (Grasp, Place, Overall and Overall_mp), all six cells replayed on the recorded predictions with the
# default pipeline of 2026-12-17, session 21: the guarded place, the place turned about the peg or the slab's
# normal, and the grasp chosen among its twins; no pipeline flag, so these remake what today's defaults do
$(foreach c,$(NDF_CELLS),results/executed/ndf_$(c)_default.json): results/executed/ndf_%_default.json:
	taxpose eval ndf --object $(call obj,$*) --pose $(call phase,$*) --trials 100 --seed 0 --workers 2 \
	--replay results/ndf_$*.json -o $@
TABLE8_EXECUTED = $(foreach c,$(NDF_CELLS),results/executed/ndf_$(c)_default.json)
table8-executed: $(TABLE8_EXECUTED)
# the carry's squeeze chosen on validation (issue 19; slip_diagnosis item 9): the models' predictions on 100 val
# trials recorded once (run with the default 50 N), then replayed with each carry force of CARRY_FORCES (N a finger)
# and under the constraint hold; the val split shares no instance with the test trials
CARRY_FORCES = 5 15
carry-val: $(foreach f,$(CARRY_FORCES),results/val/ndf_mug_upright_grip$(f).json) results/val/ndf_mug_upright_constraint.json \
	results/val/ndf_mug_upright_mass300g.json
# (static pattern rules over the six cells: a pattern as wide as ndf_%.json would also claim, say,
# ndf_mug_upright_guarded.json itself whenever its record is not there yet)
$(foreach c,$(NDF_CELLS),results/val/ndf_$(c).json): results/val/ndf_%.json:
	taxpose eval ndf --object $(call obj,$*) --pose $(call phase,$*) --split val --trials 100 --seed 0 --workers 2 \
	--grasp-model $(call ndf_model,$(call obj,$*),grasp) --place-model $(call ndf_model,$(call obj,$*),place) \
	--no-guarded-place --no-slab-turns --no-grasp-twins -o $@
# (expanded in each recipe, so $* is that rule's stem)
val_replay = taxpose eval ndf --object $(call obj,$*) --pose $(call phase,$*) --split val --trials 100 --seed 0 \
	--workers 2 --replay results/val/ndf_$*.json --place-turns
define carry_rule
results/val/ndf_%_grip$(1).json: results/val/ndf_%.json
	$$(val_replay) --hold friction --carry-grip $(1) --no-guarded-place --no-slab-turns --no-grasp-twins -o $$@
endef
$(foreach f,$(CARRY_FORCES),$(eval $(call carry_rule,$(f))))
results/val/ndf_%_constraint.json: results/val/ndf_%.json
	$(val_replay) --hold constraint --no-guarded-place --no-slab-turns --no-grasp-twins -o $@
# ... and with the object weighing 0.3 kg from the carry's start, a mug's real weight (slip_diagnosis items 5, 9)
results/val/ndf_%_mass300g.json: results/val/ndf_%.json
	$(val_replay) --hold friction --carry-mass 0.3 --no-guarded-place --no-slab-turns --no-grasp-twins -o $@
# ... and the same with the place's final approach guarded: where the predicted goal is inside the anchor or the
# table as reconstructed, it comes down the approach and stops on contact instead of failing (goal_in_collision)
results/executed/ndf_%_guarded.json:
	taxpose eval ndf --object $(call obj,$*) --pose $(call phase,$*) --trials 100 --seed 0 --workers 2 \
	--replay results/ndf_$*.json --hold friction --place-turns --guarded-place --no-slab-turns --no-grasp-twins -o $@
# ... and guarded with a bowl's or bottle's place turned about the slab's normal where the arm cannot carry the
# prediction (Table 8's Overall_mp for the slab cells: the default pipeline since 2026-12-17)
results/executed/ndf_%_guarded_slab.json:
	taxpose eval ndf --object $(call obj,$*) --pose $(call phase,$*) --trials 100 --seed 0 --workers 2 \
	--replay results/ndf_$*.json --hold friction --place-turns --guarded-place --slab-turns --no-grasp-twins -o $@
# (both chosen on validation: the val predictions replayed guarded, then guarded with the slab's turns)
results/val/ndf_%_guarded.json: results/val/ndf_%.json
	$(val_replay) --hold friction --guarded-place --no-slab-turns --no-grasp-twins -o $@
results/val/ndf_%_guarded_slab.json: results/val/ndf_%.json
	$(val_replay) --hold friction --guarded-place --slab-turns --no-grasp-twins -o $@
# ... and the default pipeline with the grasp chosen among its twins (the issue-19 chooser, off by default)
results/val/ndf_%_twins.json: results/val/ndf_%.json
	$(val_replay) --hold friction --guarded-place --slab-turns --grasp-twins -o $@
# ... and with every default of today (no pipeline flag: since session 21 the twins and the slab's up-facing fit)
$(foreach c,$(NDF_CELLS),results/val/ndf_$(c)_default.json): results/val/ndf_%_default.json: results/val/ndf_%.json
	taxpose eval ndf --object $(call obj,$*) --pose $(call phase,$*) --split val --trials 100 --seed 0 --workers 2 \
	--replay $< -o $@
# ... and on 100 more val trials (seed 1), recorded with the default pipeline, then replayed with the twins
$(foreach c,$(NDF_CELLS),results/val/ndf_$(c)_seed1.json): results/val/ndf_%_seed1.json:
	taxpose eval ndf --object $(call obj,$*) --pose $(call phase,$*) --split val --trials 100 --seed 1 --workers 2 \
	--grasp-model $(call ndf_model,$(call obj,$*),grasp) --place-model $(call ndf_model,$(call obj,$*),place) \
	--guarded-place --slab-turns --no-grasp-twins -o $@
results/val/ndf_%_seed1_twins.json: results/val/ndf_%_seed1.json
	taxpose eval ndf --object $(call obj,$*) --pose $(call phase,$*) --split val --trials 100 --seed 1 --workers 2 \
	--replay $< --hold friction --place-turns --guarded-place --slab-turns --grasp-twins -o $@
# ... and the same under the constraint hold: what the fingers' hold costs (for comparison, not Table 8)
results/executed/ndf_%_turns_constraint.json:
	taxpose eval ndf --object $(call obj,$*) --pose $(call phase,$*) --trials 100 --seed 0 --workers 2 \
	--replay results/ndf_$*.json --hold constraint --place-turns --no-guarded-place --no-slab-turns --no-grasp-twins -o $@
# Table 7's curves: from scratch against pretrained embeddings, both 1000 steps of the earlier recipe
runs/%_scratch/model.pt: data/ndf/%.h5 data/ndf/%_val.h5
	taxpose train data/ndf/$*.h5 --val data/ndf/$*_val.h5 -o runs/$*_scratch $(NDF_CURVE_SET) \
	--set train.steps=1000 $(call resume,runs/$*_scratch)
runs/%_pretrained/model.pt: data/ndf/%.h5 data/ndf/%_val.h5
	taxpose train data/ndf/$*.h5 --val data/ndf/$*_val.h5 -o runs/$*_pretrained $(NDF_CURVE_SET) \
	--set train.steps=1000 $(call pre_$(call phase,$*),$(call obj,$*)) $(call resume,runs/$*_pretrained)
runs/%/model.pt: data/ndf/%.h5 data/ndf/%_val.h5
	taxpose train data/ndf/$*.h5 --val data/ndf/$*_val.h5 -o runs/$* $(NDF_SET) \
	$(if $(NDF_STEPS_$*),--set train.steps=$(NDF_STEPS_$*)) $(call pre_$(call phase,$*),$(call obj,$*)) \
	$(call resume,runs/$*)
results/pretrain_curves_%.png: runs/mug_%_pretrained/model.pt runs/mug_%_scratch/model.pt
	$(PYTHON) -m taxpose_cli.curves "from scratch=runs/mug_$*_scratch" "pretrained embeddings=runs/mug_$*_pretrained" \
	--max-step 1000 --title "ndf.mug_$*: validation on unseen mugs" -o $@ --json results/pretrain_curves_$*.json

# Ablations (Tables 5, 6 and 7, issue 17) on upright mug hanging: each row is a mug place run that differs from
# the shipped place model's (runs/mug_place: the NDF recipe, NDF_STEPS_mug_place steps, pretrained mug and rack
# embeddings) only in its settings, with the same demos, validation set, seed and step count (the budget cap);
# each is evaluated on 100 upright test trials, seed 0, teleported, with the shipped grasp model. `scratch` is
# also Table 7's from-scratch run (python -m taxpose_cli.time_to_bar on it and on runs/mug_place).
# The 16-dim row pretrains 16-dim embeddings (data/emb/<category>_16.pt).
ABLATIONS ?= dot noresid uniform frozen scratch mlp emb16 nodisp nocorr nocons scaled \
	full_s1 noresid_s1 mlp_s1 frozen_s1 emb16_s1
ABL_SET_dot = --set model.correspondence=dot
ABL_SET_noresid = --set model.residuals=false
ABL_SET_uniform = --set model.weights=uniform
ABL_SET_frozen = --freeze-embedding
ABL_SET_mlp = --set model.cross=mlp
ABL_SET_emb16 = --set model.emb_dims=16
# the loss rows of Table 6 (Eq. 22's weights: loss.disp, loss.cons = lambda1, loss.corr = lambda2)
ABL_SET_nodisp = --set loss.disp=0
ABL_SET_nocorr = --set loss.corr=0
ABL_SET_nocons = --set loss.cons=0
ABL_SET_scaled = --set loss.disp=0 --set loss.cons=1.1
# second seeds (issue 17: a surprising row gets one, and so does the full model it is compared with)
ABL_SET_full_s1 = --set train.seed=1
ABL_SET_noresid_s1 = $(ABL_SET_noresid) --set train.seed=1
ABL_SET_mlp_s1 = $(ABL_SET_mlp) --set train.seed=1
ABL_SET_frozen_s1 = $(ABL_SET_frozen) --set train.seed=1
ABL_SET_emb16_s1 = $(ABL_SET_emb16) --set train.seed=1
ABL_SET_nodisp_s1 = $(ABL_SET_nodisp) --set train.seed=1
# issue 20: the no-L_disp grasp again, to be timed alone on both cores (`OMP_NUM_THREADS=2 make
# results/time_to_model/grasp_nodisp_alone_bar.json TTB_WORKERS=2`, no other job beside it)
ABL_SET_nodisp_alone = $(ABL_SET_nodisp)
ABL_SET_nodisp_s1_alone = $(ABL_SET_nodisp_s1)
# `full`: the shipped recipe itself (no setting changed), so `make results/ablations/full_grasp.json` trains the
# full grasp model again on the day's machine, the same-precision baseline of the grasp rows
ABL_SET_full =
ABL_PRE = --pretrained-action data/emb/mug$(1).pt --pretrained-anchor data/emb/rack$(1).pt
ABL_PRE_dot = $(call ABL_PRE,)
ABL_PRE_noresid = $(call ABL_PRE,)
ABL_PRE_uniform = $(call ABL_PRE,)
ABL_PRE_frozen = $(call ABL_PRE,)
ABL_PRE_scratch =
ABL_PRE_mlp = $(call ABL_PRE,)
ABL_PRE_emb16 = $(call ABL_PRE,_16)
ABL_PRE_full_s1 = $(call ABL_PRE,)
ABL_PRE_noresid_s1 = $(call ABL_PRE,)
ABL_PRE_mlp_s1 = $(call ABL_PRE,)
ABL_PRE_frozen_s1 = $(call ABL_PRE,)
ABL_PRE_emb16_s1 = $(call ABL_PRE,_16)
ABL_PRE_nodisp = $(call ABL_PRE,)
ABL_PRE_nocorr = $(call ABL_PRE,)
ABL_PRE_nocons = $(call ABL_PRE,)
ABL_PRE_scaled = $(call ABL_PRE,)
ABL_CURVES = "full=runs/mug_place" $(foreach a,$(ABLATIONS),"$(a)=runs/abl_$(a)_place")
reproduce-ablations: $(foreach a,$(ABLATIONS),results/ablations/$(a).json) \
	$(foreach a,$(ABL_GRASP_ROWS),results/ablations/$(a)_both.json) \
	$(foreach a,$(ABL_GRASP_ONLY),results/ablations/$(a)_grasp.json) results/ablations/curves.png \
	results/ablations/curves_grasp.png
data/emb/%_16.pt:
	taxpose pretrain --category $* -o $@ $(PRE_SET) --set train.emb_dims=16 \
	--set train.steps=$(if $(filter mug,$*),1000,500)
runs/abl_emb16_place/model.pt runs/abl_emb16_s1_place/model.pt: data/emb/mug_16.pt data/emb/rack_16.pt
runs/abl_%_place/model.pt: data/ndf/mug_place.h5 data/ndf/mug_place_val.h5 data/emb/mug.pt data/emb/rack.pt
	taxpose train data/ndf/mug_place.h5 --val data/ndf/mug_place_val.h5 -o runs/abl_$*_place $(NDF_SET) \
	--set train.steps=$(NDF_STEPS_mug_place) $(ABL_SET_$*) $(ABL_PRE_$*) $(call resume,runs/abl_$*_place)
# (the shipped grasp model is read, not a prerequisite: as one, make would retrain it wherever runs/mug_grasp is absent)
results/ablations/%.json: runs/abl_%_place/model.pt
	taxpose eval ndf --object mug --pose upright --trials 100 --seed 0 --workers 2 --no-executed \
	--grasp-model data/models/ndf_mug_grasp.pt --place-model $< -o $@
# the shipped models evaluated as the rows are, on the day's machine: the baseline of rows trained elsewhere
# (session 22's 16-dim rows, fp32 on a machine without AMX), in its precision and in bf16
results/ablations/full_here.json results/ablations/full_here_bf16.json: results/ablations/full_here%.json:
	taxpose eval ndf --object mug --pose upright --trials 100 --seed 0 --workers 2 --no-executed \
	--grasp-model data/models/ndf_mug_grasp.pt --place-model data/models/ndf_mug_place.pt \
	$(if $(filter _bf16,$*),--precision bf16) -o $@
# The paper ablates both phases: a grasp row is a mug grasp run that differs from the shipped grasp model's
# (runs/mug_grasp: the NDF recipe's 1500 steps, pretrained gripper and mug embeddings) only in its settings,
# evaluated with the same row's place model (`<row>_both.json`: Grasp, Place and Overall all ablated).
# ABL_GRASP_ROWS are the rows run so far; `make results/ablations/<row>_both.json` runs any other.
ABL_GRASP_ROWS ?= emb16 mlp frozen nodisp
ABL_GRASP_PRE = --pretrained-action data/emb/gripper$(1).pt --pretrained-anchor data/emb/mug$(1).pt
ABL_GRASP_PRE_emb16 = $(call ABL_GRASP_PRE,_16)
runs/abl_emb16_grasp/model.pt: data/emb/gripper_16.pt data/emb/mug_16.pt
runs/abl_%_grasp/model.pt: data/ndf/mug_grasp.h5 data/ndf/mug_grasp_val.h5 data/emb/gripper.pt data/emb/mug.pt
	taxpose train data/ndf/mug_grasp.h5 --val data/ndf/mug_grasp_val.h5 -o runs/abl_$*_grasp $(NDF_SET) \
	$(ABL_SET_$*) $(or $(ABL_GRASP_PRE_$*),$(call ABL_GRASP_PRE,)) \
	$(call resume,runs/abl_$*_grasp)
results/ablations/%_both.json: runs/abl_%_grasp/model.pt runs/abl_%_place/model.pt
	taxpose eval ndf --object mug --pose upright --trials 100 --seed 0 --workers 2 --no-executed \
	--grasp-model $< --place-model runs/abl_$*_place/model.pt -o $@
# `<row>_grasp.json`: the grasp row alone, placed by the shipped place model (as a place row is grasped by the
# shipped grasp model); ABL_GRASP_ONLY are the rows measured so far
ABL_GRASP_ONLY ?= dot noresid nodisp_s1 uniform full
results/ablations/%_grasp.json: runs/abl_%_grasp/model.pt
	taxpose eval ndf --object mug --pose upright --trials 100 --seed 0 --workers 2 --no-executed \
	--grasp-model $< --place-model data/models/ndf_mug_place.pt -o $@
# time to the grasp bar of a grasp row (issue 20's check, on validation only: the checkpoints whose validation error
# meets 45°, in step order, until one grasps >= 0.95 of 50 upright val trials, placed by the shipped place model);
# a bar never met is a result too (exit 1, the report written)
TTB_WORKERS ?= 1
TTB_GRASP = --until 'val_rot_err_deg<=45' --success-key grasp --min 0.95 --eval-cmd 'taxpose eval ndf --object mug \
	--pose upright --split val --trials 50 --seed 0 --workers $(TTB_WORKERS) --no-executed --grasp-model {ckpt} \
	--place-model data/models/ndf_mug_place.pt -o {out}'
results/time_to_model/grasp_%_bar.json: runs/abl_%_grasp/model.pt
	$(PYTHON) -m taxpose_cli.time_to_bar runs/abl_$*_grasp $(TTB_GRASP) --json $@ || test $$? = 1
# the grasp rows' validation curves against steps (their runs ran on different machines, precisions and loads, so
# not against minutes), from the metrics each row's run leaves, copied beside its results; the shipped grasp
# model's curve is issue 20's run (results/time_to_model/grasp_new_metrics.jsonl)
ABL_GRASP_CURVES ?= full dot noresid uniform frozen mlp emb16 nodisp nodisp_s1
ABL_GRASP_LABEL_full = full (fp32, retrained)
results/ablations/%_grasp_metrics.jsonl results/ablations/%_grasp_config.toml: runs/abl_%_grasp/model.pt
	cp runs/abl_$*_grasp/metrics.jsonl results/ablations/$*_grasp_metrics.jsonl
	cp runs/abl_$*_grasp/config.toml results/ablations/$*_grasp_config.toml
results/ablations/curves_grasp.png: $(foreach a,$(ABL_GRASP_CURVES),results/ablations/$(a)_grasp_metrics.jsonl)
	$(PYTHON) -m taxpose_cli.curves "shipped (bf16)=results/time_to_model/grasp_new_metrics.jsonl" \
	$(foreach a,$(ABL_GRASP_CURVES),"$(or $(ABL_GRASP_LABEL_$(a)),$(a))=results/ablations/$(a)_grasp_metrics.jsonl") \
	--title "ndf.mug_grasp ablations: validation on unseen mugs (tilted up to 150 deg)" \
	-o $@ --json results/ablations/curves_grasp.json
# the checkpoint that first met a grasp row's bar, scored once on the 100 upright test trials (the final figure of
# the model the bar chose; nothing is chosen on it)
results/time_to_model/grasp_%_bar_test.json: results/time_to_model/grasp_%_bar.json
	ckpt=$$($(PYTHON) -c "import json,sys; d=json.load(open(sys.argv[1])); print(d['checkpoint']) if d['met'] \
	else sys.exit(sys.argv[1] + ': bar not met')" $<) && taxpose eval ndf --object mug --pose upright --trials 100 \
	--seed 0 --workers 2 --no-executed --grasp-model $$ckpt --place-model data/models/ndf_mug_place.pt -o $@
results/ablations/curves.png: $(foreach a,$(ABLATIONS),runs/abl_$(a)_place/model.pt)
	$(PYTHON) -m taxpose_cli.curves $(ABL_CURVES) --x time --title "ndf.mug_place ablations: validation on unseen mugs" \
	-o $@ --json results/ablations/curves.json

# PartNet-Mobility (Table 9): 1000 training pairs over the seen instances and every well-defined goal, 100
# validation pairs on the seen instances (another seed: no test instance), 280 test pairs on the unseen ones
# (whose furniture designs no seen instance has); the reference's one random camera per sample and one
# labelled goal site per instance and goal (the generator's defaults). TAX-Pose GC at the budget settings
# below (batch 8, 1024 anchor points instead of 16 and 1800), validated every 100 steps and stopped when
# PN_PATIENCE validations in a row bring no better one (model.pt: the best), at most PN_MAX_STEPS, then a
# second, annealing stage (below) whose int8 copy is the shipped data/models/partnet_gc.pt. A TAX-Pose model
# per goal on 250 pairs of its goal, the Goal Flow baseline on the goal-conditioned pairs, stopped the same way;
# E_R / E_t per category and goal in Table 9's averaging. PN_MAX_MINUTES=M caps each training at M wall-clock
# minutes and makes its best validation final.
PN_SET ?= --set train.batch_size=8 --set sample.anchor_points=1024 \
	--set train.checkpoint_every=100 --set train.val_every=100 --set train.val_samples=16
PN_PATIENCE ?= 5
PN_MAX_STEPS ?= 3000
PN_MAX_MINUTES ?=
PN_STOP = --patience $(PN_PATIENCE) --set train.steps=$(PN_MAX_STEPS) \
	$(if $(PN_MAX_MINUTES),--max-minutes $(PN_MAX_MINUTES),)
# a training of TRAIN VAL RUN [ARGS] stopped on validation; with PN_MAX_MINUTES, a run that the budget ended
# is made final from its best validation (--resume --finish)
pn_train = taxpose train $(1) --val $(2) -o $(3) $(PN_SET) $(4) $(PN_STOP) $(call resume,$(3)) \
	$(if $(PN_MAX_MINUTES),&& (test -f $(3)/model.pt || taxpose train $(1) --val $(2) -o $(3) $(PN_SET) $(4) \
	$(PN_STOP) --resume --finish),)
PN_GOALS = in on left right
PN_BASELINES = e2e_bc e2e_dagger traj_flow
reproduce-partnet: results/partnet_gc.json results/partnet_per_goal.json results/partnet_per_goal_128min.json \
	results/partnet_goal_flow.json \
	$(foreach b,$(PN_BASELINES),results/partnet_$(b).json) results/partnet_e2e_dagger2.json \
	results/partnet_e2e_bc_even.json results/partnet_e2e_dagger_even.json results/partnet_traj_flow_even.json \
	results/partnet_reference.json results/partnet_reference_even.json
data/partnet/all.h5:
	taxpose data generate partnet --goal all -n 1000 --seed 0 --workers 2 -o $@
data/partnet/all_val.h5:
	taxpose data generate partnet --goal all -n 100 --seed 2 --workers 2 -o $@
data/partnet/all_test.h5:
	taxpose data generate partnet --goal all -n 280 --split test --seed 1 --workers 2 -o $@
data/partnet/goal_%_val.h5:
	taxpose data generate partnet --goal $* -n 40 --seed 2 --workers 2 -o $@
data/partnet/goal_%.h5:
	taxpose data generate partnet --goal $* -n 250 --seed 0 --workers 2 -o $@
runs/partnet_gc/model.pt: data/partnet/all.h5 data/partnet/all_val.h5
	$(call pn_train,$<,data/partnet/all_val.h5,runs/partnet_gc)
# TAX-Pose GC's second stage, the shipped model: the first stage was still improving at its PN_MAX_STEPS cap, so
# the second starts from the first's int8 copy (--init: a new Adam; the weights it was measured with) and anneals
# over PN_GC2_STEPS steps, a half cosine from train.lr (1e-4, the first stage's constant rate) to 1e-6, on the same
# pairs with the same validation. Its patience is its number of validations (PN_GC2_STEPS / 100): an annealing
# stage gains at its end, where its rate is low, so it runs to the end, and model.pt is its best validation. Its
# start is validated as step 0: model.pt is the first stage's model again if no step does better.
PN_GC2_STEPS ?= 1000
PN_GC2_PATIENCE ?= 10
runs/partnet_gc/model_int8.pt: runs/partnet_gc/model.pt
	taxpose export $< -o $@ --weights int8
runs/partnet_gc2/model.pt: private override PN_MAX_STEPS = $(PN_GC2_STEPS)
runs/partnet_gc2/model.pt: private override PN_PATIENCE = $(PN_GC2_PATIENCE)
runs/partnet_gc2/model.pt: runs/partnet_gc/model_int8.pt data/partnet/all.h5 data/partnet/all_val.h5
	$(call pn_train,data/partnet/all.h5,data/partnet/all_val.h5,runs/partnet_gc2,--init $< \
	--set train.lr_schedule=cosine --set train.min_lr=1e-6)
runs/partnet_%/model.pt: data/partnet/goal_%.h5 data/partnet/goal_%_val.h5
	$(call pn_train,$<,data/partnet/goal_$*_val.h5,runs/partnet_$*)
runs/partnet_goal_flow/model.pt: data/partnet/all.h5 data/partnet/all_val.h5
	$(call pn_train,$<,data/partnet/all_val.h5,runs/partnet_goal_flow,--method goal-flow)
# The end-to-end baselines (App. G.2.4) on the expert's step demos of the same pairs (`taxpose data
# trajectories`: OMPL paths cut into steps of <= 5 cm and 10 deg): E2E BC trained on them; E2E DAgger and
# Trajectory Flow one DAgger round further (the first policy rolled out from PN_DAGGER_DEMOS of the training
# starts, evenly spread, PN_DAGGER_STATES visited states each labelled with the expert's step from there,
# aggregated with the steps: the expert's plans are the round's cost), each stopped as above.
# The expert plans in PN_EXPERT_SHARDS processes, contiguous blocks of the pairs merged in order (the same steps
# in the same order as one process's); each shard resumes on its own.
PN_EXPERT_SHARDS ?= 2
pn_expert_shards = $(shell seq 0 $$(($(PN_EXPERT_SHARDS) - 1)))
# pn_steps: the expert's step demos of the pairs $(1), its paths turning as `--turn $(2)` says, written to $@
pn_steps = printf '%s\n' $(pn_expert_shards) | xargs -P $(PN_EXPERT_SHARDS) -I{} sh -c 'test -f $@.shard{}.h5 || \
	taxpose data trajectories $(1) -o $@.shard{}.h5 --turn $(2) --shard {}/$(PN_EXPERT_SHARDS)' && \
	taxpose data merge $(foreach i,$(pn_expert_shards),$@.shard$(i).h5) -o $@ && \
	rm -f $(foreach i,$(pn_expert_shards),$@.shard$(i).h5)
# the rows' expert: the planner's own turns
data/partnet/%_steps.h5: data/partnet/%.h5
	$(call pn_steps,$<,planned)
# the expert whose paths turn evenly from start to goal where that is free (`--turn even`; the E2E BC line under
# the rows): its steps are data/partnet/{all,all_val}_even_steps.h5
data/partnet/%_even_steps.h5: data/partnet/%.h5
	$(call pn_steps,$<,even)
runs/partnet_e2e_bc/model.pt: data/partnet/all_steps.h5 data/partnet/all_val_steps.h5
	$(call pn_step_train,e2e-bc)
# E2E BC on the even-turning expert's steps, chosen on its validation steps (the line under the E2E BC row)
runs/partnet_e2e_bc_even/model.pt: data/partnet/all_even_steps.h5 data/partnet/all_val_even_steps.h5
	$(call pn_step_train,e2e-bc)
runs/partnet_traj_flow0/model.pt: data/partnet/all_steps.h5 data/partnet/all_val_steps.h5
	$(call pn_step_train,traj-flow)
# a step policy's validations are ranked by its steps' translation error: a step turns at most 10 deg, and a
# degree of error about the centroid moves the points millimetres where the translation's error is centimetres;
# on a fixed 256 of the ~4900 validation steps (on PN_SET's 16 the mean moved by +-0.5 cm from one validation
# to the next, as much as 1000 steps of training gained, and patience stopped on that noise)
PN_STEP_SELECT = --select val_trans_err_m --set train.val_samples=256
# pn_step_train: the step policy of method $(1) trained on the rule's first prerequisite, validated on its
# second, in the target's directory
pn_step_train = $(call pn_train,$<,$(word 2,$^),$(@D),--method $(1) $(PN_STEP_SELECT))
PN_DAGGER_DEMOS ?= 100
PN_DAGGER_STATES ?= 8
# the round rolls out in PN_EXPERT_SHARDS processes too (contiguous blocks of the starts, the first after the
# steps; merged in order, the unsharded aggregate)
# pn_dagger: the round of policy $(1) aggregated with the earlier steps $(2), written to $@, the expert turning
# as `--turn $(3)` says (as it did for those steps)
pn_dagger = printf '%s\n' $(pn_expert_shards) | xargs -P $(PN_EXPERT_SHARDS) -I{} sh -c 'test -f $@.shard{}.h5 || \
	taxpose data dagger data/partnet/all.h5 -m $(1) --steps $(2) -o $@.shard{}.h5 \
	--demos $(PN_DAGGER_DEMOS) --states $(PN_DAGGER_STATES) --turn $(3) --shard {}/$(PN_EXPERT_SHARDS)' && \
	taxpose data merge $(foreach i,$(pn_expert_shards),$@.shard$(i).h5) -o $@ && \
	rm -f $(foreach i,$(pn_expert_shards),$@.shard$(i).h5)
data/partnet/dagger_%.h5: runs/partnet_%/model.pt data/partnet/all_steps.h5
	$(call pn_dagger,$<,data/partnet/all_steps.h5,planned)
# a round on a policy of the even-turning expert's steps, relabelled by that expert (the shorter stem wins over
# the rule above): E2E DAgger's on its E2E BC, Trajectory Flow's on its first policy
data/partnet/dagger_%_even.h5: runs/partnet_%_even/model.pt data/partnet/all_even_steps.h5
	$(call pn_dagger,$<,data/partnet/all_even_steps.h5,even)
runs/partnet_e2e_dagger_even/model.pt: data/partnet/dagger_e2e_bc_even.h5 data/partnet/all_val_even_steps.h5
	$(call pn_step_train,e2e-dagger)
# Trajectory Flow on the even-turning expert: its first policy on that expert's steps, one round on it, and the
# policy trained on the aggregate
runs/partnet_traj_flow0_even/model.pt: data/partnet/all_even_steps.h5 data/partnet/all_val_even_steps.h5
	$(call pn_step_train,traj-flow)
runs/partnet_traj_flow_even/model.pt: data/partnet/dagger_traj_flow0_even.h5 data/partnet/all_val_even_steps.h5
	$(call pn_step_train,traj-flow)
# a second E2E DAgger round (the line under Table 9's E2E DAgger row; two rounds did better than one on the
# validation pairs): E2E DAgger rolled out, its states relabelled and aggregated with the first round's aggregate,
# and a policy trained anew on that
data/partnet/dagger2_e2e_dagger.h5: runs/partnet_e2e_dagger/model.pt data/partnet/dagger_e2e_bc.h5
	$(call pn_dagger,$<,data/partnet/dagger_e2e_bc.h5,planned)
runs/partnet_e2e_dagger2/model.pt: data/partnet/dagger2_e2e_dagger.h5 data/partnet/all_val_steps.h5
	$(call pn_step_train,e2e-dagger)
runs/partnet_e2e_dagger/model.pt: data/partnet/dagger_e2e_bc.h5 data/partnet/all_val_steps.h5
	$(call pn_step_train,e2e-dagger)
runs/partnet_traj_flow/model.pt: data/partnet/dagger_traj_flow0.h5 data/partnet/all_val_steps.h5
	$(call pn_step_train,traj-flow)
# beside Table 9: the not-moving errors, the step policies' rollout lengths and turns on every 28th test pair,
# and the expert's turns on the validation steps
results/partnet_reference.json: $(foreach b,$(PN_BASELINES),runs/partnet_$(b)/model.pt) data/partnet/all_test.h5 \
		data/partnet/all_val_steps.h5
	$(PYTHON) -m taxpose_partnet.reference $@ data/partnet/all_test.h5 --steps data/partnet/all_val_steps.h5 \
	$(foreach b,$(PN_BASELINES),runs/partnet_$(b)/model.pt)
# the same for E2E BC on the even-turning expert, against that expert's validation steps
results/partnet_reference_even.json: runs/partnet_e2e_bc_even/model.pt data/partnet/all_test.h5 \
		data/partnet/all_val_even_steps.h5
	$(PYTHON) -m taxpose_partnet.reference $@ data/partnet/all_test.h5 --steps data/partnet/all_val_even_steps.h5 $<
results/partnet_%.json: runs/partnet_%/model.pt data/partnet/all_test.h5
	taxpose eval partnet -m $< $(PN_EVAL) -o $@
# the same on the 100 validation pairs (seen instances, seed 2): for choosing between runs, e.g. whether a second
# DAgger round is better than the first, without looking at the test pairs
results/val/partnet_%.json: runs/partnet_%/model.pt data/partnet/all_val.h5
	taxpose eval partnet -m $< --data data/partnet/all_val.h5 --seed 0 -o $@
data/models/partnet_gc.pt: runs/partnet_gc2/model.pt
	taxpose export $< -o $@ --weights int8
PN_EVAL = --data data/partnet/all_test.h5 --seed 0
results/partnet_gc.json: data/models/partnet_gc.pt data/partnet/all_test.h5
	taxpose eval partnet -m $< $(PN_EVAL) -o $@
results/partnet_goal_flow.json: runs/partnet_goal_flow/model.pt data/partnet/all_test.h5
	taxpose eval partnet -m $< $(PN_EVAL) -o $@
# the four per-goal models evaluated together: the same records as the merge below of the same runs (the
# committed file is Table 9's 30-minute per-goal row, made with PN_MAX_MINUTES=30)
results/partnet_per_goal.json: $(foreach g,$(PN_GOALS),runs/partnet_$(g)/model.pt) data/partnet/all_test.h5
	taxpose eval partnet $(foreach g,$(PN_GOALS),-m runs/partnet_$(g)/model.pt) $(PN_EVAL) -o $@
# the four per-goal models trained 128 min (sessions 30 and 31; `make runs/partnet_<goal>/model.pt
# PN_MAX_MINUTES=128`), each evaluated apart (results/partnet_<goal>.json), merged into one Table 9 result
results/partnet_per_goal_128min.json: $(foreach g,$(PN_GOALS),results/partnet_$(g).json)
	$(PYTHON) scripts/partnet_merge.py $(foreach g,$(PN_GOALS),$(g)=results/partnet_$(g).json) -o $@

clean:
	rm -rf .pytest_cache build *.egg-info
