# `sudo make install` / `sudo make uninstall` (PURGE=1 also removes the config, token, recordings and user).
# DESTDIR stages the install under a directory for packaging; PREFIX is where the virtualenv goes.
# Included from the top-level Makefile.

PREFIX ?= /opt/roverd
DESTDIR ?=
BINDIR ?= /usr/local/bin
UNITDIR ?= /etc/systemd/system
UDEVDIR ?= /etc/udev/rules.d
INSTALL_ENV = DESTDIR="$(DESTDIR)" PREFIX="$(PREFIX)" BINDIR="$(BINDIR)" UNITDIR="$(UNITDIR)" \
              UDEVDIR="$(UDEVDIR)" PYTHON="$(or $(PYTHON),python3)"

.PHONY: install uninstall

install:
	$(INSTALL_ENV) sh scripts/install.sh

uninstall:
	$(INSTALL_ENV) sh scripts/uninstall.sh $(if $(PURGE),--purge)
