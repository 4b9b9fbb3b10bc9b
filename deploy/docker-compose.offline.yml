# Override of docker-compose.yml for a workstation where Docker Hub and ghcr.io cannot be reached
# (offline, or behind a registry mirror that lacks these images): the third-party services run on
# stand-in images that deploy/local-images.sh builds from Debian's packages, and the project's image
# builds on its Debian base. Grafana has no such stand-in (no package registry carries it): it is in
# the `grafana` profile here, so `up` leaves it out.
#
#   deploy/local-images.sh
#   docker compose -f docker-compose.yml -f deploy/docker-compose.offline.yml up --build
#
# Or once in .env: COMPOSE_FILE=docker-compose.yml:deploy/docker-compose.offline.yml
# Settings (environment or .env): VGAIFOSO_LOCAL_PREFIX, the prefix of the local images (default
# vgaifoso-local, as the script's), and those of .env.example, of which these matter most here:
#   VGAIFOSO_PACKAGE_INDEX_URL  PyPI or a mirror of it
#   VGAIFOSO_TORCH_INDEX_URL    torch's index (a folder torch/ with the wheel, served over HTTP, is one)
#   VGAIFOSO_EXTRA_CA_FILE      a PEM bundle to trust while building (a TLS-intercepting proxy's CA)
# The build's steps run on the host's network (`network: host`): Docker's bridge may have no route
# out (dockerd --iptables=false), and a package index served on the host's loopback is reachable so.

x-local-build: &local-build
  network: host
  args:
    BASE_IMAGE: ${VGAIFOSO_LOCAL_PREFIX:-vgaifoso-local}/python:3.11-bookworm
    PIP_IMAGE: ${VGAIFOSO_LOCAL_PREFIX:-vgaifoso-local}/python:3.11-bookworm

services:
  redis:
    image: ${VGAIFOSO_LOCAL_PREFIX:-vgaifoso-local}/redis:bookworm
    pull_policy: never
  redis-exporter:
    image: ${VGAIFOSO_LOCAL_PREFIX:-vgaifoso-local}/redis-exporter:bookworm
    pull_policy: never
  prometheus:
    image: ${VGAIFOSO_LOCAL_PREFIX:-vgaifoso-local}/prometheus:bookworm
    pull_policy: never
  grafana:
    profiles: [grafana]
  ray-head:
    build: *local-build
  ray-worker:
    build: *local-build
  trainer:
    build: *local-build
