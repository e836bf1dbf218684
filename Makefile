# The two commands of the README. Both set everything up first (idempotent, fast when done).
.PHONY: setup run test test-avx2 bench clean

SCENARIO ?= day_straight
EPISODES ?= 1

setup:
	bash scripts/setup.sh

run: setup
	scripts/in_env.sh drive --scenario $(SCENARIO) --episodes $(EPISODES) --imagine --record runs/bags/drive-$$(date +%Y%m%d-%H%M%S)

test: setup
	scripts/in_env.sh python -m pytest tests -q

# The suite as an AVX2-only CPU (AMD Zen, older Intel) runs it, on any x86-64 machine: torch's ATen
# kernels, oneDNN and MKL limited to AVX2 (NOTES.md section 8). CI runs it after `make test`.
test-avx2: setup
	ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2 \
	scripts/in_env.sh python -c "import torch; print('[test-avx2] torch CPU capability:', torch.backends.cpu.get_cpu_capability())"
	ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2 \
	scripts/in_env.sh python -m pytest tests -q

bench: setup
	scripts/in_env.sh python -m i2d_bringup.bench_bridge

clean:
	rm -rf build install log
