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
mkdir -p "$PREFIX" /etc/niuts
python3 -m venv "$PREFIX/.venv"
"$PREFIX/.venv/bin/pip" install --quiet --require-hashes -r "$SRC/requirements.lock"
"$PREFIX/.venv/bin/pip" install --quiet --no-deps "$SRC"
if [ ! -e /etc/niuts/config.toml ]; then
    install -m 0644 "$SRC/config.toml" /etc/niuts/config.toml
    sed -i 's/^allow_service_user = true .*/allow_service_user = false/; s/^# group = "niuts-op".*/group = "niuts-op"/; s/^operator_groups = \[\].*/operator_groups = ["niuts-op"]/' /etc/niuts/config.toml
fi
unit=/etc/systemd/system/niuts.service
sed "s|/opt/niuts|$PREFIX|g" "$SRC/systemd/niuts.service" > "$unit.new"
systemd-analyze verify "$unit.new"
mv "$unit.new" "$unit"
systemctl daemon-reload
systemctl enable niuts.service
echo "installed: $unit (start it with: systemctl start niuts; operators join group niuts-op)"
