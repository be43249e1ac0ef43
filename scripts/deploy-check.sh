#!/usr/bin/env bash
# Validates the Kubernetes manifests in deploy/k8s/ against Kubernetes' own API schema, strictly
# (unknown fields refused), with kubernetes-validate from PyPI (pinned; its schemas ship in the
# package, so nothing is fetched at check time), installed into target/deploy-venv on first use.
# No cluster is needed, and none is started: this proves the manifests are well-formed objects
# of the API version they name, not that they run.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${CARGO_TARGET_DIR:-target}/deploy-venv
version=1.37.0
if ! "$venv/bin/kubernetes-validate" --version 2>/dev/null | grep -q "$version"; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet "kubernetes-validate==$version"
fi
"$venv/bin/kubernetes-validate" --strict --kubernetes-version 1.37.0 deploy/k8s/*.yaml
