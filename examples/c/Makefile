# The C++ embedding example, built with the system compiler against the ssr-gpu library.
#
#   cargo build --release          # target/release/libssr_gpu.so and libssr_gpu.a
#   make -C examples/c             # examples/c/embed: linked to libssr_gpu.so (rpath to LIBDIR)
#   make -C examples/c static      # examples/c/embed-static: libssr_gpu.a linked in, no .so needed
#
# Variables: LIBDIR (where the library is; default target/release of this checkout), BUILD (where
# the programs go; default this directory), CXX (default the system's c++), CXXFLAGS.

ROOT := $(abspath $(dir $(lastword $(MAKEFILE_LIST)))/../..)
LIBDIR ?= $(ROOT)/target/release
BUILD ?= .
ifeq ($(origin CXX),default)
CXX := c++
endif
CXXFLAGS ?= -std=c++17 -O2 -Wall -Wextra -pedantic
# What libssr_gpu.a needs from the system (Linux, glibc): Rust's standard library's list, as
# `rustc --crate-type staticlib --print native-static-libs` prints it; the C libraries of the
# dependencies (libjpeg-turbo, calloca) are inside libssr_gpu.a, and the Vulkan loader is opened
# at run time, so neither is linked here.
STATIC_LIBS := -lgcc_s -lutil -lrt -lpthread -lm -ldl -lc

.PHONY: all static clean
all: $(BUILD)/embed
static: $(BUILD)/embed-static

$(BUILD)/embed: embed.cpp $(ROOT)/include/ssr_gpu.h $(LIBDIR)/libssr_gpu.so
	@mkdir -p $(@D)
	$(CXX) $(CXXFLAGS) -I$(ROOT)/include embed.cpp -o $@ -L$(LIBDIR) -lssr_gpu -Wl,-rpath,$(LIBDIR)

$(BUILD)/embed-static: embed.cpp $(ROOT)/include/ssr_gpu.h $(LIBDIR)/libssr_gpu.a
	@mkdir -p $(@D)
	$(CXX) $(CXXFLAGS) -I$(ROOT)/include embed.cpp -o $@ $(LIBDIR)/libssr_gpu.a $(STATIC_LIBS)

$(LIBDIR)/libssr_gpu.so $(LIBDIR)/libssr_gpu.a:
	@echo "$@ is missing: run 'cargo build --release' in $(ROOT) first, or set LIBDIR" >&2; exit 1

clean:
	rm -f $(BUILD)/embed $(BUILD)/embed-static
