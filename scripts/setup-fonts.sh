#!/usr/bin/env bash
# The font the plots' text is drawn with (fleet::plot): DejaVu Sans from
# Debian's fonts-dejavu-core. Idempotent: does nothing when it is there.
set -euo pipefail
FONT=/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf
if [ ! -f "$FONT" ] && [ -z "${SAFEPICKING_FONT:-}" ]; then
    echo "installing fonts-dejavu-core (Debian package: the plots' font)" >&2
    SUDO=""
    [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q fonts-dejavu-core >/dev/null
fi
echo "plot font: ${SAFEPICKING_FONT:-$FONT}"
