# vo — build, test, demo, bench. `make test` is what CI runs (.ci/run).
CARGO ?= cargo
VO := target/release/vo
DEMO_DIR ?= data/synth/demo

.PHONY: build test test-only demo ablation bench fmt lint clean

build:
	$(CARGO) build --release --workspace

fmt:
	$(CARGO) fmt --all

lint:
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --release --workspace --all-targets -- -D warnings

test: lint test-only

test-only:
	$(CARGO) test --release --workspace

demo: build
	DEMO_WORLD=$(DEMO_DIR) bash scripts/demo.sh

ablation: build
	DEMO_WORLD=$(DEMO_DIR) bash scripts/ablation.sh

bench: build
	$(VO) bench --preset tiny
	$(VO) bench --preset paper

clean:
	$(CARGO) clean
