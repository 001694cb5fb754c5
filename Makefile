# SCALE-COMM ROS: every target bootstraps .venv itself on a fresh machine (idempotent).
#   make demo   the main job (see README)
#   make test   the whole test suite (what CI runs)
#   make bench  the benchmarks whose figures go to BENCHMARKS.md
SHELL := /bin/bash
PYTHON_BOOT ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
# pytest workers for make test: one per core (ROS tests reserve domains across processes).
TEST_WORKERS ?= $(shell nproc)
# The stamp is rebuilt only when the pins or the message definitions change.
STAMP := $(VENV)/.stamp-deps
MSG_STAMP := $(VENV)/.stamp-msgs
MSG_FILES := $(wildcard msg_schemas/msg/*.msg) msg_schemas/CMakeLists.txt msg_schemas/package.xml \
	$(wildcard third_party/tf2_msgs/msg/*.msg) third_party/tf2_msgs/CMakeLists.txt \
	third_party/tf2_msgs/package.xml

# Never let any ROS process of ours reach beyond this machine.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export MPLBACKEND := Agg

.PHONY: setup browser demo test bench bench-repr bench-ppo bench-tables plan-tables bench-convergence bench-shared-queue bench-marl plan-marl bench-anchors soak lint format clean

setup: $(STAMP) $(MSG_STAMP) browser

# The dashboard's browser test drives Debian's chromium through Playwright (Playwright's own
# browser download is not reachable here). Installed as root when missing (apt lists refreshed
# only if the first try finds no package); without root or apt the test skips and says why.
browser:
	@command -v chromium >/dev/null 2>&1 || { \
		if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
			echo "make: installing Debian's chromium for the dashboard's browser test"; \
			export DEBIAN_FRONTEND=noninteractive; \
			apt-get install -y -qq --no-install-recommends chromium >/dev/null 2>&1 || \
			{ apt-get update -qq && apt-get install -y -qq --no-install-recommends chromium >/dev/null; } \
			|| echo "make: chromium could not be installed: the dashboard's browser test will skip"; \
		else echo "make: no chromium and not root: the dashboard's browser test will skip"; fi; }

$(STAMP): requirements.txt setup.py
	@command -v $(PYTHON_BOOT) >/dev/null 2>&1 || { echo "error: $(PYTHON_BOOT) not found; install Python 3.11 (ROS 2 Jazzy wheels are cp311 only)" >&2; exit 1; }
	@test -x $(PY) || $(PYTHON_BOOT) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip >/dev/null
	$(PY) -m pip install --quiet -r requirements.txt 2>&1 | grep -v "is ignored: it is neither a file nor a directory" || true
	@$(PY) -c "import torch, sys; sys.exit(0 if '+cpu' in torch.__version__ or not torch.cuda.is_available() else 1)" || { echo "error: a CUDA torch build got installed; expected the pinned CPU build" >&2; exit 1; }
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e . >/dev/null
	@touch $@

$(MSG_STAMP): $(STAMP) $(MSG_FILES) tools/build_msgs.sh
	bash tools/build_msgs.sh $(VENV)
	@touch $@

demo: setup
	@mkdir -p out
	$(PY) -m scalecomm_ros.cli launch warehouse --agents 3 --mode lockstep \
		--steps 300 --record out/demo --trajectory-png out/demo_trajectories.png --headless \
		--overwrite

test: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m pytest -q -n $(TEST_WORKERS) tests

# Speed benchmarks (figures -> BENCHMARKS.md). The two tables below take an hour or more each.
bench: setup
	$(PY) bench/sim_speed.py
	$(PY) bench/ssl_runtime.py
	$(PY) bench/trainer_speed.py --env warehouse --recurrent
	$(PY) bench/trainer_speed.py --env tj-easy --method aecomm --recurrent
	$(PY) bench/ros_executors.py
	$(PY) bench/ros_loop.py
	$(PY) bench/fleet_trust.py
	$(PY) bench/topic_tools.py
	$(PY) bench/across_hosts.py

# 10 minutes of 32 robots at 10 Hz realtime in 2 agent hosts: memory growth, missed actions.
soak: setup
	$(PY) bench/ros_loop.py --sizes 32 --hosts 2 --soak 600

# The paper's representation table (Phase I: 7 rows x 3 seeds + controls, paper settings) on the
# decentralised scenario, for the 3-robot and the 8-robot fleet.
bench-repr: setup
	$(PY) bench/ssl_table.py --scenario decentralised --layout small --out runs/ssl_table_dec_small
	$(PY) bench/ssl_table.py --scenario decentralised --layout medium --out runs/ssl_table_dec_medium

# The throughput table (Phase II: reference rows, every PPO row x 3 seeds x 20 held-out worlds,
# paired comparisons) on the decentralised scenario, for both fleets, at the budget BENCHMARKS.md
# reports (16 iterations), two runs at a time on a local Ray.
bench-ppo: setup
	$(PY) bench/ppo_table.py --scenario decentralised --layout small --runs runs/ppo_table_dec_small --iterations 16 --backend ray --train-ssl
	$(PY) bench/ppo_table.py --scenario decentralised --layout medium --runs runs/ppo_table_dec_medium --iterations 16 --backend ray --train-ssl

# The throughput tables at convergence (issue: published levels): both fleets, the rows of every
# communication method, feed-forward and recurrent, with the reference rows (auction, planner),
# 3 seeds x 20 held-out worlds, 64 iterations (4x the table above). The table's "last-quarter
# gain" column says whether a row converged; run again with a larger --iterations to train on
# from the checkpoints. `make plan-tables` prices what is left in CPU hours (each row measured
# for two learning steps: minutes); on a Ray cluster add --ray-address HEAD_IP:6379 to each line.
TABLE_ROWS = none scalecomm dial aecomm cacl none-gru scalecomm-gru dial-gru aecomm-gru cacl-gru
# Held-out deliveries every 4 iterations as each run trains: the curves the convergence
# column ("last-quarter gain") is computed from.
TABLE_EVAL = --set eval_every=4 --set eval_episodes=20
# Each finished run is recorded in results/ (in git: runs/ stays on the machine that trained it),
# and a run recorded there is not trained again, on this machine or the next.
TABLES_SMALL = --scenario decentralised --layout small --runs runs/tables_small --records results/tables_small --iterations 64 --rows $(TABLE_ROWS) $(TABLE_EVAL)
TABLES_MEDIUM = --scenario decentralised --layout medium --runs runs/tables_medium --records results/tables_medium --iterations 64 --rows $(TABLE_ROWS) $(TABLE_EVAL)
# Each table's best learned run replaces the shipped policy of its layout only when it beats it
# on fresh worlds (paired 95 % interval above zero; policies/ship.py). The tables are made
# from the records (every seed, any machine); the policy files are the runs' on this machine.
bench-tables: setup
	$(PY) bench/ppo_table.py $(TABLES_SMALL) --backend ray --train-ssl
	$(PY) -m policies ship --runs results/tables_small --policies runs/tables_small --scenario decentralised --layout small --write
	$(PY) bench/ppo_table.py $(TABLES_MEDIUM) --backend ray --train-ssl
	$(PY) -m policies ship --runs results/tables_medium --policies runs/tables_medium --scenario decentralised --layout medium --write

# The tables' convergence test where a curve's last quarter is too noisy to tell (docs/ppo.md):
# the `none` and `scalecomm` rows at twice the budget, seed 0, on each table's Phase I, paired
# world by world with the same seed of the table (scalecomm eval --against).
CONVERGENCE = --rows none scalecomm --seeds 0 --iterations 128 $(TABLE_EVAL) --train-ssl
bench-convergence: setup
	$(PY) bench/ppo_table.py --scenario decentralised --layout small --runs runs/tables_small_128 --ssl-dir runs/tables_small/ssl --records results/tables_small_128 $(CONVERGENCE) --backend ray
	$(PY) -m policies eval --runs results/tables_small_128 --against results/tables_small --scenario decentralised --layout small --out results/tables_small_128/table
	$(PY) bench/ppo_table.py --scenario decentralised --layout medium --runs runs/tables_medium_128 --ssl-dir runs/tables_medium/ssl --records results/tables_medium_128 $(CONVERGENCE) --backend ray
	$(PY) -m policies eval --runs results/tables_medium_128 --against results/tables_medium --scenario decentralised --layout medium --out results/tables_medium_128/table

plan-tables: setup
	$(PY) bench/ppo_table.py $(TABLES_SMALL) --plan
	$(PY) bench/ppo_table.py $(TABLES_MEDIUM) --plan

# Both tables on the shared-queue world (the first world; BENCHMARKS.md keeps its tables).
bench-shared-queue: setup
	$(PY) bench/ssl_table.py --scenario shared-queue --out runs/ssl_table_shared
	$(PY) bench/ppo_table.py --scenario shared-queue --runs runs/ppo_table_shared --train-ssl

# The paper's benchmark figure at the sources' budgets: Traffic-Junction, Predator-Prey, Find-Goal
# x 6 communication methods x 5 seeds, recurrent, 6.1 M env steps a run (`make plan-marl` prices
# what is left: about 34 CPU hours from nothing, and runs cost 1.3-1.5x their price; a day on 2
# cores, a run's time on a Ray cluster with --ray-address; resumes where it stopped, and skips
# what results/figure records).
bench-marl: setup
	$(PY) bench/marl_figure.py --backend ray --runs runs/figure --records results/figure --out docs/figure_records.png --table results/figure/table.md

plan-marl: setup
	$(PY) bench/marl_figure.py --runs runs/figure --records results/figure --plan

# The runs the anchors need beyond the figure (docs/marl.md "Published | ours"): the IC3Net row
# (dial on each car's own reward) and CommNet's (dial, and none, on the team-mean reward), and
# the IC3Net row again at 4x the budget (policies.benchmarks.LONG_ITERATIONS), 5 seeds each;
# then the published | ours table from every record.
bench-anchors: setup
	$(PY) bench/marl_figure.py --backend ray --runs runs/figure --records results/figure --envs tj-easy --methods dial --out runs/figure/anchors_dial.png --table runs/figure/anchors_dial.md
	$(PY) bench/marl_figure.py --backend ray --runs runs/figure_team_reward --records results/figure_team_reward --envs tj-easy --methods dial none --set team_reward=1.0 --out runs/figure_team_reward/figure.png --table runs/figure_team_reward/table.md
	$(PY) bench/marl_figure.py --backend ray --runs runs/figure_tj_long --records results/figure_tj_long --envs tj-easy --methods dial --iterations 6000 --out runs/figure_tj_long/figure.png --table runs/figure_tj_long/table.md
	$(PY) -m policies anchors --runs results/figure results/figure_team_reward results/figure_tj_long --episodes 10000 --out results/anchors.md --plot docs/anchors.png

lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

# Apply the house style (ruff's formatter and its safe fixes).
format: setup
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

clean:
	rm -rf build install log runs .pytest_cache
