# roomba: the two commands (make demo, make test) and the developer targets.
SHELL := /bin/bash
CARGO ?= cargo
OUT ?= out
export APRILTAG_SYS_METHOD := pkg-config

.PHONY: setup build demo test check fmt clippy bench clean

setup:
	@scripts/setup

build: setup
	$(CARGO) build --release

# Plan the default world, calibrate the simulated robot, run the plan in the
# simulator (rendered camera, real detector, 0.9 s delay, virtual MegaPi on a pty),
# print the figures and write the pictures.
demo: build
	@mkdir -p $(OUT)
	./target/release/roomba plan --config config.toml -o $(OUT)/plan.csv --png $(OUT)/plan.png --svg $(OUT)/plan.svg
	./target/release/roomba coverage $(OUT)/plan.csv --config config.toml --png $(OUT)/plan_coverage.png
	./target/release/roomba calibrate --sim --fast --pose 0.6,1.25,0 --config config.toml -o $(OUT)/motors.toml
	./target/release/roomba sim --plan $(OUT)/plan.csv --config config.toml --motors $(OUT)/motors.toml --render --out $(OUT)/run
	@echo "pictures: $(OUT)/plan.png $(OUT)/plan.svg $(OUT)/plan_coverage.png $(OUT)/run/coverage.png $(OUT)/run/slam.png $(OUT)/run/slam.gif $(OUT)/run/errors.png"

test: setup
	$(CARGO) test --all-targets

fmt:
	$(CARGO) fmt --all -- --check

clippy: setup
	$(CARGO) clippy --all-targets -- -D warnings

check: setup fmt clippy test

bench: setup
	$(CARGO) bench

clean:
	$(CARGO) clean
	rm -rf $(OUT)
