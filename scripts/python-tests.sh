#!/usr/bin/env bash
# The Python package's tests (python/): a build venv under the cargo target dir with maturin
# and the test dependencies pinned (made on first use, reused after), the Rust half's
# formatting and lints (its own workspace, so the root's gates do not cover it), then the wheel
# users install: built by maturin, installed into a fresh venv that sees no Rust toolchain,
# and tested there with pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
target=${CARGO_TARGET_DIR:-target}
venv=$target/python-venv
pins=("gymnasium==1.4.0" "numpy==2.4.6" "pytest==9.2.0")
build_pins=("${pins[@]}" "maturin==1.16.0")
if ! "$venv/bin/python" -c "
import sys, importlib.metadata as m
sys.exit(any(m.version(p.split('==')[0]) != p.split('==')[1] for p in sys.argv[1:]))
" "${build_pins[@]}" 2>/dev/null; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet "${build_pins[@]}"
fi
# PyO3's build script asks this interpreter for the Python it builds against.
export PYO3_PYTHON
PYO3_PYTHON="$(cd "$venv/bin" && pwd)/python"
# The Rust half's own unit tests (the vector env's thread crew) run here, not in the wheel.
(cd python && cargo fmt --check && cargo clippy --release --locked --all-targets -- -D warnings \
  && cargo test --release --locked --quiet)

# The wheel (manylinux, as maturin's audit of the extension's symbols allows on this glibc).
wheels=$target/wheels
rm -rf "$wheels"
"$venv/bin/maturin" build --release --locked --manifest-path python/Cargo.toml \
  --interpreter "$PYO3_PYTHON" --out "$wheels" --strip --quiet
wheel=$(ls "$wheels"/kerb_racing-*-manylinux*.whl)
echo "built $(basename "$wheel")"

# A fresh venv, and no Rust toolchain on the PATH it installs and runs with: the wheel must
# need none.
fresh=$target/python-wheel-venv
rm -rf "$fresh"
python3 -m venv "$fresh"
no_rust_path=$(tr ':' '\n' <<<"$PATH" | grep -v -e '\.cargo' -e 'rustup' | paste -sd: -)
without_rust=(env -u CARGO_HOME -u RUSTUP_HOME -u RUSTUP_TOOLCHAIN -u PYO3_PYTHON PATH="$no_rust_path")
if "${without_rust[@]}" sh -c 'command -v cargo || command -v rustc' >/dev/null; then
  echo "a Rust toolchain is still on the PATH the wheel is tested with" >&2
  exit 1
fi
# pygame for render_mode="human" (the package's optional extra, as Gymnasium's box2d one).
"${without_rust[@]}" "$fresh/bin/pip" install --quiet "${pins[@]}" "pygame-ce==2.5.8" "$wheel"
# The window test (python/tests/test_human.py) on a real X server, Debian's Xvfb, captured with
# xwd (x11-apps).
if ! command -v xvfb-run >/dev/null || ! command -v xwd >/dev/null; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq xvfb x11-apps >/dev/null
fi
"${without_rust[@]}" xvfb-run -a -s "-screen 0 1280x1024x24" \
  "$fresh/bin/pytest" python/tests -q -p no:cacheprovider
