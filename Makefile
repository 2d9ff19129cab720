# roomba: the two commands (make demo, make test) and the developer targets.
SHELL := /bin/bash
CARGO ?= cargo
OUT ?= out
export APRILTAG_SYS_METHOD := pkg-config

.PHONY: setup build demo test check fmt clippy bench clean firmware-check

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

# The serial driver against the real MegaPi firmware: Makeblock's Firmware_for_MegaPi
# (third-party test data in ../shared, read-only) built for the ATmega2560, run on
# simavr with UART0 on a pty (scripts/firmware/), and driven by the real MotorDriver
# (tests/firmware.rs). FIRMWARE_BURST_SECS sets the 20 Hz burst's length (120 s).
FIRMWARE_SRC ?= ../shared/external/makeblock-firmware
FIRMWARE_OUT ?= target/firmware

firmware-check:
	@if [ ! -f "$(FIRMWARE_SRC)/examples/Firmware_for_MegaPi/Firmware_for_MegaPi.ino" ]; then \
	  echo "firmware-check: the MegaPi firmware sources are missing: $(FIRMWARE_SRC) (from $$(pwd))" >&2; \
	  echo "firmware-check: they live in ../shared next to the repository; set FIRMWARE_SRC=DIR to use another copy" >&2; \
	  exit 1; \
	fi
	@scripts/setup --firmware
	@echo "firmware-check: building Firmware_for_MegaPi and the simavr harness into $(FIRMWARE_OUT)/"
	@$(MAKE) --no-print-directory -f scripts/firmware/firmware.mk -j2 FW_SRC=$(FIRMWARE_SRC) OUT=$(FIRMWARE_OUT)
	@echo "firmware-check: not exercised under simavr: the servos (Servo library built, never driven),"
	@echo "firmware-check:   the encoder/stepper slots and every sensor (no parts attached to the emulated pins),"
	@echo "firmware-check:   the real H-bridges and motors (the check reads the chip's PWM registers and direction pins),"
	@echo "firmware-check:   the USB adapter's DTR auto-reset (the harness reboots the chip when the test opens the port),"
	@echo "firmware-check:   the bootloader (the ELF starts at once after a reset)"
	FIRMWARE_HARNESS=$(abspath $(FIRMWARE_OUT))/harness FIRMWARE_ELF=$(abspath $(FIRMWARE_OUT))/Firmware_for_MegaPi.elf \
	  $(CARGO) test --test firmware -- --ignored --test-threads=1 --nocapture

bench: setup
	$(CARGO) bench

clean:
	$(CARGO) clean
	rm -rf $(OUT)
