#!/usr/bin/env bash
# Installs the optional Debian packages the project uses, where they are missing and apt is usable.
#   install-system-deps.sh demo   what `make demo` uses: Graphviz (the diagram SVG), EGL (rendering)
#   install-system-deps.sh test   those and what only tests use (the default): Chromium (the
#                                 Meshcat screenshot test), PostgreSQL (the distributed search tests)
set -u
for_what=${1:-test}
case "$for_what" in
  demo|test) ;;
  *) echo "usage: $0 [demo|test]" >&2; exit 2 ;;
esac
need=()
command -v dot >/dev/null 2>&1 || need+=(graphviz)
for lib in libEGL.so.1 libEGL_mesa.so.0; do
  ldconfig -p 2>/dev/null | grep -q "$lib" || { need+=(libegl1 libegl-mesa0 libgl1-mesa-dri); break; }
done
if [ "$for_what" = test ]; then
  command -v chromium >/dev/null 2>&1 || need+=(chromium)
  { command -v initdb || ls /usr/lib/postgresql/*/bin/initdb; } >/dev/null 2>&1 || need+=(postgresql)
fi
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -ne 0 ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "optional system packages missing (${need[*]}); install them for the diagram SVG, rendering," \
       "and (tests) the screenshot and PostgreSQL search tests" >&2
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq >/dev/null 2>&1 || true
apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null 2>&1 ||
  echo "could not install ${need[*]}; what needs them is skipped" >&2
exit 0
