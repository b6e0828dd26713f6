#!/usr/bin/env bash
# Installs a Vulkan CPU device (Mesa's lavapipe) new enough for SAPIEN / ManiSkill3.
#
# SAPIEN needs a Vulkan device even for state observations, and the lavapipe of Debian 12
# (Mesa 22) is too old for it; the one in <codename>-backports (Mesa 25) works. The backports
# source is derived from this machine's own Debian sources (deb822 file under
# /etc/apt/sources.list.d/, or /etc/apt/sources.list): the same mirror and keyring, suite
# "<codename>-backports". Idempotent: when the backports lavapipe is installed it only prints
# the ICD file. Prints the path of the ICD json for VK_ICD_FILENAMES on its last line.
set -euo pipefail

lavapipe_icd() {  # the lavapipe ICD json (Mesa 25 names it lvp_icd.json, older ones add the arch)
  local f
  for f in /usr/share/vulkan/icd.d/lvp_icd.json "/usr/share/vulkan/icd.d/lvp_icd.$(uname -m).json"; do
    [ -f "$f" ] && { echo "$f"; return 0; }
  done
  return 1
}

mesa_major() {  # major version of the installed mesa-vulkan-drivers, 0 when absent
  local v
  v=$(dpkg-query -W -f='${Status} ${Version}' mesa-vulkan-drivers 2>/dev/null || true)
  case "$v" in
    "install ok installed "*) v=${v##* }; v=${v#*:}; echo "${v%%.*}" ;;
    *) echo 0 ;;
  esac
}

if [ "$(mesa_major)" -ge 24 ] && lavapipe_icd; then
  exit 0
fi

if [ "$(id -u)" -ne 0 ]; then
  echo "install_lavapipe.sh: needs root (apt-get) to install mesa-vulkan-drivers" >&2
  exit 1
fi

. /etc/os-release
codename=${VERSION_CODENAME:?install_lavapipe.sh: /etc/os-release has no VERSION_CODENAME}
suite="$codename-backports"
list=/etc/apt/sources.list.d/$suite.sources

if ! grep -rqs -- "$suite" /etc/apt/sources.list /etc/apt/sources.list.d/; then
  # the first source whose suites include the release itself: its mirror and keyring
  uri="" key=""
  for f in /etc/apt/sources.list.d/*.sources; do
    [ -f "$f" ] || continue
    read -r uri key < <(awk -v s="$codename" '
      function flush() { if (!done && uris != "" && (" " suites " ") ~ (" " s " ")) { print uris, key; done = 1 } uris = suites = key = "" }
      /^[[:space:]]*$/ { flush(); next }
      /^URIs:/ { uris = $2 } /^Suites:/ { $1 = ""; suites = $0 } /^Signed-By:/ { key = $2 }
      END { flush() }' "$f") || true
    [ -n "$uri" ] && break
  done
  if [ -z "$uri" ] && [ -f /etc/apt/sources.list ]; then
    uri=$(awk -v s="$codename" '$1 == "deb" && $3 == s { for (i = 2; i <= NF; i++) if ($i ~ /:\/\//) { print $i; exit } }' /etc/apt/sources.list)
  fi
  [ -n "$uri" ] || { echo "install_lavapipe.sh: no Debian source for $codename found under /etc/apt" >&2; exit 1; }
  {
    echo "Types: deb"
    echo "URIs: $uri"
    echo "Suites: $suite"
    echo "Components: main"
    [ -n "$key" ] && echo "Signed-By: $key"
  } > "$list.tmp"
  mv "$list.tmp" "$list"
fi

export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends -t "$suite" mesa-vulkan-drivers libvulkan1 >/dev/null
[ "$(mesa_major)" -ge 24 ] || { echo "install_lavapipe.sh: mesa-vulkan-drivers from $suite is older than 24" >&2; exit 1; }
lavapipe_icd || { echo "install_lavapipe.sh: no lavapipe ICD json after the install" >&2; exit 1; }
