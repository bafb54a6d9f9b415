# One-command workspace. `make demo` and `make test` set everything up first (idempotent: stamp
# files under .venv/ skip the steps whose inputs did not change).
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMPS := $(VENV)/.stamps
PYTHON_PACKAGES := medor_core medor_sim_bridge medor_perception medor_dynamics medor_planner medor_bringup
MSG_SOURCES := $(wildcard src/medor_msgs/msg/*.msg src/medor_msgs/srv/*.srv src/medor_msgs/action/*.action) src/medor_msgs/CMakeLists.txt src/medor_msgs/package.xml
PKG_METADATA := $(foreach p,$(PYTHON_PACKAGES),src/$(p)/setup.py src/$(p)/setup.cfg src/$(p)/package.xml)
# Tests and nodes share a 2-core machine: one torch/BLAS thread each (see README).
export OMP_NUM_THREADS ?= 1

# The CPU-sized GNN dynamics model shipped under models/ (see models/gnn_cpu.md): one model for
# every category (`cpu-global`: the `cpu` sizes with a global latent per garment), trained on the
# XPBD calibration's data under the bending springs (data/collect-s0: five categories, seed 0);
# collects the data if missing (resumable) and retrains from scratch (resumable: rerun after an
# interruption). 15 epochs of 300 batches (about 55 min on one thread); model.pt is the epoch with
# the lowest held-out error (epoch 11 in the shipped run). DYNAMICS_TEST_DATA: 2 trajectories per
# category of seed 7 (garments never trained or selected on), the test set of the model card.
DYNAMICS_RUN := runs/dynamics-cpu
DYNAMICS_EPOCHS ?= 15
DYNAMICS_NOISE ?= 1e-3
DYNAMICS_TEST_DATA := data/collect-s7

# Per-category XPBD parameters (src/medor_dynamics/config/xpbd_calibrated.yaml), fitted to recorded
# simulator motion of training garments (seed 0, all five categories; the evaluation's test garments
# are never used): collects the data (resumable) and runs the random search.
# Under the bending springs: Shirt 40, Trousers 20, Dress, Skirt and Jumpsuit 12 trajectories each
# (about 1-3 min a trajectory per worker: settling to rest and the spring forces; 120 and 60 on the
# limp cloth before 2026-12-17); the three small sets hold out 2 of their 12 (--validation-fraction)
# and get 20 search trials (40 for Shirt and Trousers).
XPBD_DATA := data/collect-s0
XPBD_CATEGORIES := Shirt Trousers Dress Skirt Jumpsuit
XPBD_TRAJECTORIES ?= 40 20 12 12 12
XPBD_TRIALS ?= 40
XPBD_SMALL_TRIALS ?= 20
# the seed-0 collection both the calibration and the GNN train on (resumed where present)
XPBD_COLLECT = $(VENV)/bin/medor-collect --out $(XPBD_DATA) --categories $(XPBD_CATEGORIES) --trajectories $(XPBD_TRAJECTORIES) --length 5 --workers 2 --seed 0

# Trousers under denim-like linear bending (c = 3 cm; docs/planning.md, sixteenth session): 30
# trajectories of seed 9 (garments 9 000 000 + i; 48 min with 2 workers), then the Trousers refit
# (20 trials, 18 min) on top of a copy of the shipped file, whose other categories it keeps.
DENIM_RIGIDITY := 5.3e-5
DENIM_DATA := data/collect-denim-s9
DENIM_XPBD := src/medor_dynamics/config/xpbd_calibrated_denim.yaml

# The ranking experiment of docs/planning.md: XPBD's parameters searched for the ranking of the
# planner's own candidates rather than for vertex error (bench/fit_xpbd_ranking.py). 6 tuning states
# of training garments (seed 5: garments 500 000 + i, never evaluated on; state 6 of seed 5 finds no
# C_0 / C_max < 0.7 in 20 attempts), 40 corner-pick candidates simulated from each
# (bench/probe_actions.py), then the random search; writes runs/xpbd-ranking/xpbd_ranking.yaml, not
# the shipped calibration (it did not rank better on the test states). Each step is skipped when its
# file exists.
XPBD_RANKING_DIR := runs/xpbd-ranking
XPBD_RANKING_STATES ?= 6
XPBD_RANKING_TRIALS ?= 60

# A CPU-sized perception model of one category (models in src/medor_perception/models, model cards
# beside them): regenerates its data (training garments seed 0, evaluation garments seed 1, never
# trained on) and trains from scratch; resumable. Usage: make perception-model CATEGORY=Shirt
CATEGORY ?= Shirt
CATEGORY_LOWER = $(shell echo $(CATEGORY) | tr A-Z a-z)
PERCEPTION_TRAJECTORIES ?= 120
PERCEPTION_EVAL_TRAJECTORIES ?= 8
PERCEPTION_STAGE1_EPOCHS ?= 60
PERCEPTION_STAGE2_EPOCHS ?= 45
# Adam 1e-3, not the paper's 1e-4: within the hour of a 2-core CPU it reaches a lower validation error
# (3-epoch probe on Shirt: coordinate error 0.322 at 1e-3, 0.338 at 1e-4, category mean 0.334)
PERCEPTION_LEARNING_RATE ?= 1e-3
# a model.pt to fine-tune instead of training from scratch (medor-train-perception --init-from), e.g. the
# shipped model on data of changed physics; empty = from scratch
PERCEPTION_INIT ?=
PERCEPTION_DATA := data/perception/$(CATEGORY_LOWER)
PERCEPTION_EVAL_DATA := data/perception-eval/$(CATEGORY_LOWER)
PERCEPTION_RUN := runs/perception/$(CATEGORY_LOWER)
PERCEPTION_MODELS := src/medor_perception/models

.PHONY: setup demo sim-demo test lock clean dynamics-model perception-model xpbd-calibration xpbd-calibration-denim xpbd-ranking
setup: $(STAMPS)/packages

$(STAMPS)/venv: tools/check_prereqs.sh
	bash tools/check_prereqs.sh $(PYTHON)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	mkdir -p $(STAMPS) && touch $@

$(STAMPS)/requirements: requirements.lock $(STAMPS)/venv
	$(PY) -m pip install --disable-pip-version-check -q -r requirements.lock
	touch $@

$(STAMPS)/interfaces: $(MSG_SOURCES) tools/build_interfaces.py $(STAMPS)/requirements
	$(PY) tools/build_interfaces.py
	touch $@

$(STAMPS)/packages: $(PKG_METADATA) $(STAMPS)/interfaces tools/install_share.py
	$(PY) -m pip install --disable-pip-version-check -q --no-deps --no-build-isolation $(foreach p,$(PYTHON_PACKAGES),-e src/$(p))
	$(PY) tools/install_share.py
	$(PY) -c "import rclpy, medor_msgs.msg, medor_core.codecs, torch, open3d, pybullet, mujoco"
	touch $@

# The sim-in-the-loop demo: sim_node + perception_node + dynamics_node (mujoco for Shirt, planner.yaml) + planner_node flatten a crumpled Shirt.
demo: setup
	$(VENV)/bin/medor-graph --category Shirt --seed 5 --actions 3 --out runs/demo

# The simulator alone, driven with random goals over its topics.
sim-demo: setup
	$(PY) tools/sim_demo.py

test: setup
	$(PY) -m pytest

dynamics-model: setup
	$(XPBD_COLLECT)
	$(VENV)/bin/medor-train-dynamics --data $(XPBD_DATA) --out $(DYNAMICS_RUN) --model cpu-global --epochs $(DYNAMICS_EPOCHS) --batches-per-epoch 300 --learning-rate 3e-4 --noise-std $(DYNAMICS_NOISE) --seed 0 --threads 1 --float32
	mkdir -p models && cp $(DYNAMICS_RUN)/model.pt models/gnn_cpu.pt && cp $(DYNAMICS_RUN)/metrics.json models/gnn_cpu_metrics.json && cp $(DYNAMICS_RUN)/loss.png models/gnn_cpu_loss.png
	$(VENV)/bin/medor-collect --out $(DYNAMICS_TEST_DATA) --categories $(XPBD_CATEGORIES) --trajectories 2 --length 5 --workers 2 --seed 7
	$(PY) bench/bench_dynamics.py --skip-speed --all-trajectories --data $(DYNAMICS_TEST_DATA) --checkpoint models/gnn_cpu.pt --xpbd-params-file xpbd_calibrated.yaml

xpbd-calibration: setup
	$(XPBD_COLLECT)
	$(VENV)/bin/medor-calibrate-xpbd --data $(XPBD_DATA) --categories Shirt Trousers --trials $(XPBD_TRIALS) --train-actions 60 --out src/medor_dynamics/config/xpbd_calibrated.yaml
	$(VENV)/bin/medor-calibrate-xpbd --data $(XPBD_DATA) --categories Dress Skirt Jumpsuit --validation-fraction 0.2 --trials $(XPBD_SMALL_TRIALS) --train-actions 60 --update --out src/medor_dynamics/config/xpbd_calibrated.yaml

xpbd-calibration-denim: setup
	$(VENV)/bin/medor-collect --out $(DENIM_DATA) --categories Trousers --trajectories 30 --length 5 --workers 2 --seed 9 --bending-stiffness 0 --bending-rigidity $(DENIM_RIGIDITY)
	cp src/medor_dynamics/config/xpbd_calibrated.yaml $(DENIM_XPBD)
	$(VENV)/bin/medor-calibrate-xpbd --data $(DENIM_DATA) --categories Trousers --trials 20 --train-actions 60 --update --out $(DENIM_XPBD)

xpbd-ranking: $(XPBD_RANKING_DIR)/shirt-outcomes.npz
	$(PY) bench/fit_xpbd_ranking.py --outcomes $< --trials $(XPBD_RANKING_TRIALS) --out $(XPBD_RANKING_DIR)/xpbd_ranking.yaml

$(XPBD_RANKING_DIR)/shirt-flattening.npz: | setup
	mkdir -p $(XPBD_RANKING_DIR) && $(VENV)/bin/medor-test-states --category Shirt --task flattening --count $(XPBD_RANKING_STATES) --seed 5 --resolution 0.018 --bending-stiffness 1 --out $@

$(XPBD_RANKING_DIR)/shirt-outcomes.npz: $(XPBD_RANKING_DIR)/shirt-flattening.npz
	$(PY) bench/probe_actions.py --states $< --indices $(shell seq 0 $$(($(XPBD_RANKING_STATES) - 1))) --candidates 40 --pick-strategies corners --save-outcomes $@

perception-model: setup
	$(VENV)/bin/medor-collect --out $(PERCEPTION_DATA) --categories $(CATEGORY) --trajectories $(PERCEPTION_TRAJECTORIES) --workers 2 --seed 0
	$(VENV)/bin/medor-collect --out $(PERCEPTION_EVAL_DATA) --categories $(CATEGORY) --trajectories $(PERCEPTION_EVAL_TRAJECTORIES) --workers 2 --seed 1
	$(VENV)/bin/medor-train-perception --data $(PERCEPTION_DATA) --out $(PERCEPTION_RUN) --model cpu --stage1-epochs $(PERCEPTION_STAGE1_EPOCHS) --stage2-epochs $(PERCEPTION_STAGE2_EPOCHS) --learning-rate $(PERCEPTION_LEARNING_RATE) --seed 0 --workers 1 --threads 1 $(if $(PERCEPTION_INIT),--init-from $(PERCEPTION_INIT))
	mkdir -p $(PERCEPTION_MODELS) && cp $(PERCEPTION_RUN)/model.pt $(PERCEPTION_MODELS)/perception_cpu_$(CATEGORY_LOWER).pt && cp $(PERCEPTION_RUN)/metrics.json $(PERCEPTION_MODELS)/perception_cpu_$(CATEGORY_LOWER)_metrics.json && cp $(PERCEPTION_RUN)/loss.png $(PERCEPTION_MODELS)/perception_cpu_$(CATEGORY_LOWER)_loss.png

lock:
	$(PYTHON) tools/lock_requirements.py

clean:
	rm -rf build $(VENV)
