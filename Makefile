# Two commands on a fresh machine: `make demo` and `make test`. Each does its own set-up.
CARGO ?= cargo

.PHONY: all build demo test libtorch libtorch-cuda build-cuda tmux labeler bench fmt clippy clean

all: build

# CPU libtorch 2.13 from PyPI wheels into .libtorch/ (idempotent; about 540 MB once).
libtorch:
	@bash scripts/setup-libtorch.sh

# CUDA 13 libtorch 2.13 from PyPI wheels (torch + its nvidia-* runtime wheels, hash-pinned) into
# .libtorch-cuda/ (about 2.6 GB once). `scripts/setup-libtorch.sh --cuda --dry-run` lists them.
libtorch-cuda:
	@bash scripts/setup-libtorch.sh --cuda

# wrizz linked against the CUDA libtorch, in its own target dir so the CPU build stays as it is:
# target/cuda/release/wrizz, for `--device cuda`. The rpath (build.rs) and torch's own RUNPATHs
# find every library; nothing needs LD_LIBRARY_PATH. Only the GPU driver comes from the system.
build-cuda: libtorch-cuda
	LIBTORCH=$(CURDIR)/.libtorch-cuda/torch $(CARGO) build --release --target-dir target/cuda

# The end-to-end labeler tests drive the real binary inside tmux.
tmux:
	@command -v tmux >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq tmux >/dev/null; }

build: libtorch
	$(CARGO) build --release

# The labeler alone, with no libtorch anywhere.
labeler:
	$(CARGO) build --release --no-default-features

demo: libtorch
	$(CARGO) run --release -- demo

test: libtorch tmux
	@# The annotator's build first: it must link and answer without libtorch.
	$(CARGO) build --no-default-features --bins
	$(CARGO) test --no-default-features --test cli_build
	@# The labeler's own unit tests, built as the annotator builds them (no tch).
	$(CARGO) test --no-default-features --lib
	$(CARGO) test --all-targets
	@# Tests on the real frames beside the checkout are #[ignore]d so they never pass silently
	@# without them; where the data is there they run here.
	@if [ -d ../shared/data ]; then $(CARGO) test --tests -- --ignored; \
	else echo "SKIPPED: ../shared/data not found; the tests that need it (listed as ignored above) did not run"; fi

bench: libtorch
	$(CARGO) bench

fmt:
	$(CARGO) fmt --all

clippy: libtorch
	$(CARGO) clippy --all-targets -- -D warnings

clean:
	$(CARGO) clean
