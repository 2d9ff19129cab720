# Builds Makeblock's Firmware_for_MegaPi (read-only, from ../shared) for the emulated
# ATmega2560, and the simavr harness that runs it. Invoked by `make firmware-check`:
#   make -f scripts/firmware/firmware.mk FW_SRC=... OUT=target/firmware
# Outputs: $(OUT)/Firmware_for_MegaPi.elf and $(OUT)/harness.
#
# Workarounds (see ../shared/external/makeblock-firmware/README.md):
# - the .ino gets the prototypes the Arduino IDE would generate (prototypes.sh);
# - -DDECIMAL_DIG=17 for the core's WString.cpp with avr-gcc 5.4;
# - the core's wiring_pulse.S is assembled;
# - the core and the libraries are archives, so only what the sketch uses is linked
#   (Tone.cpp and the library's MeIR.cpp both define the TIMER2 interrupt);
# - Debian's arduino-core-avr has no Servo library: the Makeblock library's own copy
#   (src/utility/avr/Servo.cpp) is built instead. Servos are not driven by any check.
#
# Everything builds and boots; what does not run under simavr is what is not on the
# emulated chip: nothing is attached to its pins, so the servos, encoder motors,
# steppers, sensors, the gyro (TWI) and the other UARTs run their code against empty
# pins, and the H-bridges and motors are absent (the harness reads the MCU's PWM and
# direction outputs). The USB adapter's DTR reset is the harness's `reset` command.

FW_SRC ?= ../shared/external/makeblock-firmware
OUT ?= target/firmware
ARDUINO ?= /usr/share/arduino/hardware/arduino/avr

CORE := $(ARDUINO)/cores/arduino
VARIANT := $(ARDUINO)/variants/mega
LIBS := $(ARDUINO)/libraries
SKETCH := $(FW_SRC)/examples/Firmware_for_MegaPi/Firmware_for_MegaPi.ino
HERE := $(dir $(lastword $(MAKEFILE_LIST)))

MCU := -mmcu=atmega2560 -DF_CPU=16000000L -DARDUINO=10807 -DARDUINO_AVR_MEGA2560 -DARDUINO_ARCH_AVR
INC := -I$(CORE) -I$(VARIANT) -I$(FW_SRC)/src -I$(LIBS)/Wire/src -I$(LIBS)/SoftwareSerial/src \
       -I$(LIBS)/SPI/src -I$(LIBS)/EEPROM/src
OPT := -Os -g -ffunction-sections -fdata-sections -w
CC := avr-gcc
CXX := avr-g++
AR := avr-gcc-ar
CFLAGS := $(MCU) $(OPT) -std=gnu11 $(INC)
CXXFLAGS := $(MCU) $(OPT) -std=gnu++11 -fno-exceptions -fno-threadsafe-statics -fpermissive \
            -DDECIMAL_DIG=17 $(INC)

CORE_C := $(wildcard $(CORE)/*.c)
CORE_CXX := $(wildcard $(CORE)/*.cpp)
CORE_S := $(CORE)/wiring_pulse.S
LIB_CXX := $(LIBS)/Wire/src/Wire.cpp $(LIBS)/SoftwareSerial/src/SoftwareSerial.cpp \
           $(LIBS)/SPI/src/SPI.cpp
LIB_C := $(LIBS)/Wire/src/utility/twi.c
MB_CXX := $(wildcard $(FW_SRC)/src/*.cpp) $(FW_SRC)/src/utility/avr/Servo.cpp

obj = $(OUT)/obj/$(1)/$(notdir $(2)).o
CORE_OBJ := $(foreach f,$(CORE_C) $(CORE_CXX) $(CORE_S),$(call obj,core,$(f)))
LIB_OBJ := $(foreach f,$(LIB_C) $(LIB_CXX),$(call obj,lib,$(f)))
MB_OBJ := $(foreach f,$(MB_CXX),$(call obj,makeblock,$(f)))

.PHONY: all
all: $(OUT)/Firmware_for_MegaPi.elf $(OUT)/harness

define compile
$(call obj,$(1),$(2)): $(2) | $(OUT)/obj/$(1)
	@echo "  AVR  $$(notdir $$<)"
	@$(if $(filter %.c,$(2)),$(CC) $(CFLAGS),$(if $(filter %.S,$(2)),$(CC) $(MCU) -x assembler-with-cpp $(INC),$(CXX) $(CXXFLAGS))) -c $$< -o $$@
endef
$(foreach f,$(CORE_C) $(CORE_CXX) $(CORE_S),$(eval $(call compile,core,$(f))))
$(foreach f,$(LIB_C) $(LIB_CXX),$(eval $(call compile,lib,$(f))))
$(foreach f,$(MB_CXX),$(eval $(call compile,makeblock,$(f))))

$(OUT)/obj/core $(OUT)/obj/lib $(OUT)/obj/makeblock $(OUT)/obj/sketch:
	@mkdir -p $@

$(OUT)/libcore.a: $(CORE_OBJ)
	@rm -f $@ && $(AR) rcs $@ $^
$(OUT)/liblibs.a: $(LIB_OBJ)
	@rm -f $@ && $(AR) rcs $@ $^
$(OUT)/libmakeblock.a: $(MB_OBJ)
	@rm -f $@ && $(AR) rcs $@ $^

$(OUT)/Firmware_for_MegaPi.cpp: $(SKETCH) $(HERE)prototypes.sh | $(OUT)/obj/sketch
	@$(HERE)prototypes.sh $< > $@
$(OUT)/obj/sketch/Firmware_for_MegaPi.o: $(OUT)/Firmware_for_MegaPi.cpp
	@echo "  AVR  Firmware_for_MegaPi.ino"
	@$(CXX) $(CXXFLAGS) -I$(dir $(SKETCH)) -c $< -o $@

$(OUT)/Firmware_for_MegaPi.elf: $(OUT)/obj/sketch/Firmware_for_MegaPi.o $(OUT)/libmakeblock.a $(OUT)/liblibs.a $(OUT)/libcore.a
	@echo "  LD   $(notdir $@)"
	@$(CC) $(MCU) -Os -Wl,--gc-sections -o $@ $< -Wl,--start-group $(OUT)/libmakeblock.a $(OUT)/liblibs.a $(OUT)/libcore.a -Wl,--end-group -lm
	@avr-size $@ | tail -1 | awk '{print "  firmware: " $$1 " bytes of text, " $$2+$$3 " bytes of RAM"}'

$(OUT)/harness: $(HERE)harness.c
	@echo "  CC   harness"
	@gcc -O2 -Wall -Wextra -I/usr/include/simavr -o $@ $< -lsimavrparts -lsimavr -lpthread -lutil
