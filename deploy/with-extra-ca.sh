#!/bin/sh
# Runs a command of a deploy/Dockerfile build step (`with-extra-ca CMD...`), trusting the build secret
# `extra_ca` (a PEM bundle, e.g. a TLS-intercepting proxy's CA) on top of the image's own CAs, for
# pip, uv and Python's ssl. Without the secret the command runs as it is. The joined bundle lives in a
# temporary file, removed afterwards: the secret reaches no layer of the image.
set -eu
secret=${EXTRA_CA_SECRET:-/run/secrets/extra_ca}  # where BuildKit mounts the secret (a test sets another)
if [ -s "$secret" ]; then
    bundle=$(mktemp)
    for system in /etc/ssl/certs/ca-certificates.crt /etc/pki/tls/certs/ca-bundle.crt; do
        if [ -s "$system" ]; then cat "$system" >> "$bundle"; break; fi
    done
    cat "$secret" >> "$bundle"
    status=0
    SSL_CERT_FILE="$bundle" PIP_CERT="$bundle" REQUESTS_CA_BUNDLE="$bundle" "$@" || status=$?
    rm -f "$bundle"
    exit "$status"
fi
exec "$@"
