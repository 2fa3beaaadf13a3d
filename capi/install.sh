#!/usr/bin/env sh
# Install libworldtokens (shared and static), its C header, the C++17 wrapper, pkg-config files
# and a CMake package, so a C or C++ project links it in two lines (docs/C_API.md):
#
#   cargo build --release -p worldtokens-capi
#   capi/install.sh --prefix "$HOME/.local"          # default prefix: /usr/local
#
# Then `pkg-config --cflags --libs worldtokens` (or worldtokens-static), or in CMake
# `find_package(worldtokens)` and `target_link_libraries(app PRIVATE worldtokens::worldtokens)`
# (or worldtokens::static). --lib-dir names the folder cargo built the libraries in (default:
# target/release beside this script; the tests pass their own build's).
set -eu

here=$(cd "$(dirname "$0")" && pwd)
prefix=/usr/local
lib_dir="$here/../target/release"
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) prefix=$2; shift 2 ;;
    --lib-dir) lib_dir=$2; shift 2 ;;
    -h|--help) sed -n '2,11p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done

# The crate's version: its own manifest's when packaged, else the workspace's.
version=$(sed -n 's/^version = "\(.*\)"/\1/p' "$here/Cargo.toml" "$here/../Cargo.toml" 2>/dev/null | head -n 1)
case "$(uname -s)" in
  Darwin) shared=libworldtokens.dylib; built=libworldtokens_capi.dylib
          # What the static library needs from the system (rustc --print native-static-libs).
          native="-framework Metal -framework QuartzCore -framework CoreGraphics -framework Foundation -lobjc -liconv -lSystem -lc -lm" ;;
  *)      shared=libworldtokens.so; built=libworldtokens_capi.so
          native="-lgcc_s -lutil -lrt -lpthread -lm -ldl -lc" ;;
esac
for f in "$built" libworldtokens_capi.a; do
  if [ ! -f "$lib_dir/$f" ]; then
    echo "install.sh: $lib_dir/$f is missing: build it first (cargo build --release -p worldtokens-capi)" >&2
    exit 1
  fi
done

mkdir -p "$prefix/lib/pkgconfig" "$prefix/lib/cmake/worldtokens" "$prefix/include"
cp "$lib_dir/$built" "$prefix/lib/$shared"
cp "$lib_dir/libworldtokens_capi.a" "$prefix/lib/libworldtokens.a"
cp "$here/include/worldtokens.h" "$here/include/worldtokens.hpp" "$prefix/include/"
if [ "$(uname -s)" = Darwin ]; then
  install_name_tool -id "@rpath/$shared" "$prefix/lib/$shared"
fi

# pkg-config: paths relative to the .pc file, so the installed tree can move.
cat > "$prefix/lib/pkgconfig/worldtokens.pc" <<PC
prefix=\${pcfiledir}/../..
libdir=\${prefix}/lib
includedir=\${prefix}/include

Name: worldtokens
Description: World Tokens robot policies on WebGPU (C ABI, shared library)
Version: $version
Libs: -L\${libdir} -lworldtokens
Cflags: -I\${includedir}
PC
cat > "$prefix/lib/pkgconfig/worldtokens-static.pc" <<PC
prefix=\${pcfiledir}/../..
libdir=\${prefix}/lib
includedir=\${prefix}/include

Name: worldtokens-static
Description: World Tokens robot policies on WebGPU (C ABI, static library)
Version: $version
Libs: \${libdir}/libworldtokens.a $native
Cflags: -I\${includedir}
PC

# CMake: imported targets worldtokens::worldtokens (shared) and worldtokens::static.
cat > "$prefix/lib/cmake/worldtokens/worldtokensConfig.cmake" <<CMAKE
# worldtokens $version (written by capi/install.sh).
get_filename_component(_wt_prefix "\${CMAKE_CURRENT_LIST_DIR}/../../.." ABSOLUTE)
if(NOT TARGET worldtokens::worldtokens)
  add_library(worldtokens::worldtokens SHARED IMPORTED)
  set_target_properties(worldtokens::worldtokens PROPERTIES
    IMPORTED_LOCATION "\${_wt_prefix}/lib/$shared"
    INTERFACE_INCLUDE_DIRECTORIES "\${_wt_prefix}/include")
  add_library(worldtokens::static STATIC IMPORTED)
  string(REPLACE " " ";" _wt_native "$native")
  set_target_properties(worldtokens::static PROPERTIES
    IMPORTED_LOCATION "\${_wt_prefix}/lib/libworldtokens.a"
    INTERFACE_INCLUDE_DIRECTORIES "\${_wt_prefix}/include"
    INTERFACE_LINK_LIBRARIES "\${_wt_native}")
endif()
unset(_wt_prefix)
CMAKE
cat > "$prefix/lib/cmake/worldtokens/worldtokensConfigVersion.cmake" <<CMAKE
# Compatible when the major version matches (the minor too while the major is 0) and the
# installed version is at least the one asked for.
set(PACKAGE_VERSION "$version")
string(REGEX MATCH "^[0-9]+\\\\.[0-9]+" _wt_have "\${PACKAGE_VERSION}")
string(REGEX MATCH "^[0-9]+\\\\.[0-9]+" _wt_want "\${PACKAGE_FIND_VERSION}")
if(PACKAGE_FIND_VERSION AND PACKAGE_VERSION VERSION_LESS PACKAGE_FIND_VERSION)
  set(PACKAGE_VERSION_COMPATIBLE FALSE)
elseif(PACKAGE_FIND_VERSION AND NOT "\${PACKAGE_FIND_VERSION_MAJOR}" STREQUAL "${version%%.*}")
  set(PACKAGE_VERSION_COMPATIBLE FALSE)
elseif(PACKAGE_FIND_VERSION AND "${version%%.*}" STREQUAL "0" AND NOT "\${_wt_have}" STREQUAL "\${_wt_want}")
  set(PACKAGE_VERSION_COMPATIBLE FALSE)
else()
  set(PACKAGE_VERSION_COMPATIBLE TRUE)
  if(PACKAGE_FIND_VERSION STREQUAL PACKAGE_VERSION)
    set(PACKAGE_VERSION_EXACT TRUE)
  endif()
endif()
CMAKE
echo "installed libworldtokens $version into $prefix (lib/$shared, lib/libworldtokens.a, include/, pkg-config, CMake)"
