# Arduino Mega 2560 build with Debian's arduino-mk (apt: arduino-mk arduino-core-avr gcc-avr avr-libc).
# From the repository root: `make firmware` (installs the toolchain if missing, builds, checks size).
ARDUINO_DIR   ?= /usr/share/arduino
ARDMK_DIR     ?= /usr/share/arduino
AVR_TOOLS_DIR ?= /usr
BOARD_TAG      = mega
BOARD_SUB      = atmega2560
MONITOR_PORT  ?= /dev/hpr-arduino
TARGET         = hpr_io
OBJDIR        ?= build-$(BOARD_TAG)-$(BOARD_SUB)
# gcc-avr 5.4's <float.h> defines DECIMAL_DIG for C99 only; the AVR core's WString.cpp (C++)
# needs it. __DECIMAL_DIG__ is the compiler's own value (9 on the AVR).
CXXFLAGS += -DDECIMAL_DIG=__DECIMAL_DIG__
CFLAGS   += -Wextra
include $(ARDMK_DIR)/Arduino.mk
