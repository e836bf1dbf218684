# The two commands of the README. Both set everything up first (idempotent, fast when done).
.PHONY: setup run test bench clean

SCENARIO ?= day_straight
EPISODES ?= 1

setup:
	bash scripts/setup.sh

run: setup
	scripts/in_env.sh drive --scenario $(SCENARIO) --episodes $(EPISODES) --record runs/bags/drive-$$(date +%Y%m%d-%H%M%S)

test: setup
	scripts/in_env.sh python -m pytest tests -q

bench: setup
	scripts/in_env.sh python -m i2d_bringup.bench_bridge

clean:
	rm -rf build install log
