#!/usr/bin/env bash
# Installs the optional Debian packages the project uses, where they are missing and apt is usable.
set -u
need=()
command -v dot >/dev/null 2>&1 || need+=(graphviz)
command -v chromium >/dev/null 2>&1 || need+=(chromium)
{ command -v initdb || ls /usr/lib/postgresql/*/bin/initdb; } >/dev/null 2>&1 || need+=(postgresql)
for lib in libEGL.so.1 libEGL_mesa.so.0; do
  ldconfig -p 2>/dev/null | grep -q "$lib" || { need+=(libegl1 libegl-mesa0 libgl1-mesa-dri); break; }
done
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -ne 0 ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "optional system packages missing (${need[*]}); install them for the diagram SVG, screenshot and PostgreSQL search tests" >&2
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq >/dev/null 2>&1 || true
apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null 2>&1 ||
  echo "could not install ${need[*]}; the tests that need them will be skipped" >&2
exit 0
