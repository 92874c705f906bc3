# Firmware of the exoskeleton's Arduino Due: portable C99 core + host tests + Cortex-M3 build.
#
#   make test    host build (gcc, ASan + UBSan) and run of firmware/test/ against the shared
#                vectors in src/exo_hw_bridge/test_vectors/ (last line "N passed, M failed");
#                the host-only access functions (host/exo_host.c, which the emulated device
#                calls through ctypes) are compiled and linked into it too
#   make cross   arm-none-eabi-gcc -mcpu=cortex-m3 -mthumb -Os build of the core into a
#                static library, a newlib link check, and the object sizes
#   make all     both;  make clean  removes build/
#   make sketch  stages exo_due.ino + the core into build/exo_due/ for arduino-cli / the IDE
#
# Outputs go to firmware/build/ (git-ignored). The Arduino sketch exo_due/ is not built
# here: there is no Arduino SAM core in the package registries (see README.md).

CC ?= gcc
ARM_CC ?= arm-none-eabi-gcc
ARM_AR ?= arm-none-eabi-ar
ARM_SIZE ?= arm-none-eabi-size

BUILD := build
CORE_SRC := core/exo_protocol.c core/exo_core.c
CORE_HDR := core/exo_protocol.h core/exo_core.h
TEST_SRC := test/test_main.c
HOST_SRC := host/exo_host.c host/exo_host.h
VECTORS_DIR := ../src/exo_hw_bridge/test_vectors

WARN := -Wall -Wextra -Werror -Wshadow -Wconversion -Wsign-conversion -Wstrict-prototypes -Wmissing-prototypes
HOST_CFLAGS := -std=c99 -pedantic -O1 -g $(WARN) -fsanitize=address,undefined -fno-sanitize-recover=all
ARM_CFLAGS := -std=c99 -mcpu=cortex-m3 -mthumb -Os -Wall -Wextra -Werror -Wshadow -Wconversion \
	-ffunction-sections -fdata-sections

ARM_OBJ := $(patsubst core/%.c,$(BUILD)/arm/%.o,$(CORE_SRC))

.PHONY: all test cross sketch clean

all: test cross

$(BUILD)/host/exo_test: $(TEST_SRC) $(CORE_SRC) $(CORE_HDR) $(HOST_SRC) | $(BUILD)/host
	$(CC) $(HOST_CFLAGS) -Icore -Ihost -o $@ $(TEST_SRC) $(CORE_SRC) host/exo_host.c

test: $(BUILD)/host/exo_test
	./$(BUILD)/host/exo_test $(VECTORS_DIR)

$(BUILD)/arm/%.o: core/%.c $(CORE_HDR) | $(BUILD)/arm
	$(ARM_CC) $(ARM_CFLAGS) -Icore -c -o $@ $<

$(BUILD)/arm/libexocore.a: $(ARM_OBJ)
	rm -f $@
	$(ARM_AR) rcs $@ $^

# Link check: the core needs nothing beyond newlib-nano's string functions.
$(BUILD)/arm/link_check.elf: test/link_check.c $(BUILD)/arm/libexocore.a
	$(ARM_CC) $(ARM_CFLAGS) -Icore --specs=nano.specs --specs=nosys.specs -Wl,--gc-sections \
		-o $@ test/link_check.c $(BUILD)/arm/libexocore.a

cross: $(BUILD)/arm/libexocore.a $(BUILD)/arm/link_check.elf
	$(ARM_SIZE) $(ARM_OBJ)
	$(ARM_SIZE) $(BUILD)/arm/link_check.elf

# The Arduino builder compiles a sketch folder and its src/ subfolder only.
sketch: exo_due/exo_due.ino $(CORE_SRC) $(CORE_HDR)
	mkdir -p $(BUILD)/exo_due/src
	cp exo_due/exo_due.ino $(BUILD)/exo_due/
	cp $(CORE_SRC) $(CORE_HDR) $(BUILD)/exo_due/src/
	@echo "staged $(BUILD)/exo_due: arduino-cli compile --fqbn arduino:sam:arduino_due_x $(BUILD)/exo_due"

$(BUILD)/host $(BUILD)/arm:
	mkdir -p $@

clean:
	rm -rf $(BUILD)
