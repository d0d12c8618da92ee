#!/bin/sh
# check-sha256.sh FILE EXPECTED — fail loudly when a downloaded file does not match its recorded checksum.
got=$(sha256sum "$1" | cut -d' ' -f1)
if [ "$got" != "$2" ]; then
  echo "error: $1 has sha256 $got, expected $2 (corrupted or changed upstream; delete it and retry)" >&2
  exit 1
fi
