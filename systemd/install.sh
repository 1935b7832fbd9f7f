#!/usr/bin/env bash
# Install the NIUTS controller as a systemd service on the treatment PC (run as root):
#
#   sudo systemd/install.sh [PREFIX]          PREFIX defaults to /opt/niuts
#
# * a system user "niuts" in the device groups it needs (dialout: serial and USB-CAN; video:
#   frame grabbers) and a group "niuts-op" for the operators (who may use `niuts ctl`);
# * the project in a virtual environment under PREFIX: exactly the locked dependencies
#   (requirements.lock, every file checked against its hash), then the project itself without
#   resolving anything again, so every treatment PC runs the same software (the SOUP list);
# * /etc/niuts/config.toml (the built-in one, if none is there; edit its backends and device
#   paths for the robot, and check it with `niuts config check /etc/niuts/config.toml`);
# * the unit, verified with `systemd-analyze verify`, enabled (not started).
set -euo pipefail
PREFIX="${1:-/opt/niuts}"
SRC="$(cd "$(dirname "$0")/.." && pwd)"
id niuts >/dev/null 2>&1 || useradd --system --no-create-home --shell /usr/sbin/nologin --groups dialout,video niuts
getent group niuts-op >/dev/null || groupadd --system niuts-op
# the service user must own its control socket's group (control.group = "niuts-op")
usermod --append --groups niuts-op niuts
mkdir -p "$PREFIX" /etc/niuts
python3 -m venv "$PREFIX/.venv"
"$PREFIX/.venv/bin/pip" install --quiet --require-hashes -r "$SRC/requirements.lock"
"$PREFIX/.venv/bin/pip" install --quiet --no-deps "$SRC"
if [ ! -e /etc/niuts/config.toml ]; then
    install -m 0644 "$SRC/config.toml" /etc/niuts/config.toml
    # the treatment PC: operators in niuts-op, the socket where `niuts ctl` looks without flags,
    # and after any restart the daemon comes up DISARMED, not tracking, not following
    sed -i 's/^allow_service_user = true .*/allow_service_user = false/; s/^# group = "niuts-op".*/group = "niuts-op"/; s/^operator_groups = \[\].*/operator_groups = ["niuts-op"]/; s|^# socket = "/run/niuts/control.sock".*|socket = "/run/niuts/control.sock"|; s/^auto_track = true .*/auto_track = false/; s/^auto_follow = true .*/auto_follow = false/' /etc/niuts/config.toml
    chgrp niuts /etc/niuts/config.toml
fi
# IPAddressAllow for the configured hosts (the output unit, OpenIGTLink servers)
hosts="$("$PREFIX/.venv/bin/python" - /etc/niuts/config.toml <<'PY'
import sys, tomllib
d = tomllib.load(open(sys.argv[1], "rb"))
hosts = {d.get("hifu", {}).get("output", {}).get("host")}
hosts |= {p.get("source", {}).get("host") for p in d.get("imaging", {}).get("planes", [])}
print(" ".join(sorted(h for h in hosts if h)))
PY
)"
unit=/etc/systemd/system/niuts.service
sed "s|/opt/niuts|$PREFIX|g" "$SRC/systemd/niuts.service" > "$unit.new"
if [ -n "$hosts" ]; then
    sed -i "s|^# IPAddressDeny=any with.*|IPAddressDeny=any\nIPAddressAllow=localhost $hosts|" "$unit.new"
fi
systemd-analyze verify "$unit.new"
mv "$unit.new" "$unit"
systemctl daemon-reload
systemctl enable niuts.service
echo "installed: $unit (start it with: systemctl start niuts; operators join group niuts-op)"
