# Build and install the C library: make [build] ; make install PREFIX=/usr/local
# Installs libosis.so (with soname symlinks), libosis.a, osis.h, osis.hpp, a pkg-config file and
# a CMake package (find_package(osis) → osis::osis, osis::osis_static).

PREFIX ?= /usr/local
LIBDIR ?= $(PREFIX)/lib
INCLUDEDIR ?= $(PREFIX)/include
CARGO ?= cargo
# Where cargo builds: target/ unless CARGO_TARGET_DIR or a cargo config says otherwise.
TARGET_DIR ?= $(shell bash scripts/target-dir.sh)
RELEASE := $(TARGET_DIR)/release

VERSION := $(shell sed -n 's/^version = "\(.*\)"/\1/p' Cargo.toml | head -n 1)
MAJOR := $(word 1,$(subst ., ,$(VERSION)))
MINOR := $(word 2,$(subst ., ,$(VERSION)))
# Before 1.0 every minor release may change the ABI (build.rs sets the same soname).
ABI := $(if $(filter 0,$(MAJOR)),0.$(MINOR),$(MAJOR))
SONAME := libosis.so.$(ABI)
# What a static link of the Rust library needs besides libc (`rustc --print native-static-libs`).
STATIC_LIBS := -lgcc_s -lutil -lrt -lpthread -lm -ldl

.PHONY: build install uninstall
build:
	$(CARGO) build --release --lib

install: build
	install -d $(DESTDIR)$(LIBDIR)/pkgconfig $(DESTDIR)$(LIBDIR)/cmake/osis $(DESTDIR)$(INCLUDEDIR)
	install -m 755 $(RELEASE)/libosis.so $(DESTDIR)$(LIBDIR)/libosis.so.$(VERSION)
	ln -sf libosis.so.$(VERSION) $(DESTDIR)$(LIBDIR)/$(SONAME)
	ln -sf $(SONAME) $(DESTDIR)$(LIBDIR)/libosis.so
	install -m 644 $(RELEASE)/libosis.a $(DESTDIR)$(LIBDIR)/libosis.a
	install -m 644 include/osis.h $(DESTDIR)$(INCLUDEDIR)/osis.h
	install -m 644 bindings/cpp/osis.hpp $(DESTDIR)$(INCLUDEDIR)/osis.hpp
	sed -e 's|@PREFIX@|$(PREFIX)|g' -e 's|@LIBDIR@|$(LIBDIR)|g' -e 's|@INCLUDEDIR@|$(INCLUDEDIR)|g' \
	    -e 's|@VERSION@|$(VERSION)|g' -e 's|@STATIC_LIBS@|$(STATIC_LIBS)|g' \
	    packaging/osis.pc.in > $(DESTDIR)$(LIBDIR)/pkgconfig/osis.pc
	sed -e 's|@VERSION@|$(VERSION)|g' -e 's|@SONAME@|$(SONAME)|g' -e 's|@STATIC_LIBS@|$(STATIC_LIBS)|g' \
	    packaging/osisConfig.cmake.in > $(DESTDIR)$(LIBDIR)/cmake/osis/osisConfig.cmake
	sed -e 's|@VERSION@|$(VERSION)|g' -e 's|@MAJOR@|$(MAJOR)|g' -e 's|@MINOR@|$(MINOR)|g' \
	    packaging/osisConfigVersion.cmake.in > $(DESTDIR)$(LIBDIR)/cmake/osis/osisConfigVersion.cmake

uninstall:
	rm -f $(DESTDIR)$(LIBDIR)/libosis.so* $(DESTDIR)$(LIBDIR)/libosis.a \
	      $(DESTDIR)$(INCLUDEDIR)/osis.h $(DESTDIR)$(INCLUDEDIR)/osis.hpp \
	      $(DESTDIR)$(LIBDIR)/pkgconfig/osis.pc
	rm -rf $(DESTDIR)$(LIBDIR)/cmake/osis
