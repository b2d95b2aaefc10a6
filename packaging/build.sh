#!/usr/bin/env bash
# Build the Linux x86_64 desktop application: a PyInstaller one-folder build of Intus, packed
# as dist/intus-VERSION-linux-x86_64.tar.gz and dist/intus_VERSION_amd64.deb (dpkg-deb), then
# smoke-tested (packaging/smoke.sh). Takes minutes and about 1.2 GB of disk (torch, VTK, Qt).
# `make package` runs it; it is not part of `make test`.
#
# PyInstaller and pyinstaller-hooks-contrib come from PyPI into the project's .venv (pinned
# below). Output: build/pyinstaller/ (work files), dist/intus/ (the application folder).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
PYINSTALLER_SPEC=${PYINSTALLER_SPEC:-"pyinstaller==6.22.3 pyinstaller-hooks-contrib==2026.9"}
VERSION=$("$PY" -c "import importlib.metadata as m; print(m.version('intus'))")
ARCH=$(uname -m)
[ "$ARCH" = x86_64 ] || { echo "build.sh: builds for Linux x86_64 only (this is $ARCH)" >&2; exit 2; }
command -v dpkg-deb >/dev/null || { echo "build.sh: dpkg-deb is missing (apt-get install dpkg)" >&2; exit 2; }

# shellcheck disable=SC2086
"$PY" -m pip install -q $PYINSTALLER_SPEC

rm -rf build/pyinstaller build/site build/wheel dist/intus
# Freeze Intus as the wheel installs it: PyInstaller cannot follow the editable install's
# import hook (intus.app -> app/ ...), so the wheel goes into build/site, ahead on the path.
"$PY" -m build --wheel --no-isolation --skip-dependency-check --outdir build/wheel . >/dev/null
"$PY" -m pip install -q --no-deps --no-index --target build/site build/wheel/intus-*.whl
export PYTHONPATH="$PWD/build/site${PYTHONPATH:+:$PYTHONPATH}"
# Intus finds its predictors, trainers and version through package metadata (entry points),
# its label tables / landmarks as package data; the body model (anny), the OpenSim model
# (nimblephysics), warp, the DICOM codecs and Dask's configuration carry data files and
# native libraries that are imported lazily.
"$PY" -m PyInstaller --noconfirm --clean --onedir --name intus \
  --workpath build/pyinstaller --distpath dist --specpath build/pyinstaller --paths build/site \
  --copy-metadata intus --collect-submodules intus --collect-data intus \
  --collect-all anny --collect-all nimblephysics --collect-all warp --collect-data roma \
  --collect-all pylibjpeg --collect-all libjpeg --collect-all openjpeg --collect-all rle --collect-all jpeg_ls \
  --collect-data pydicom --collect-data highdicom --collect-data dask --collect-data distributed \
  --copy-metadata dask --copy-metadata distributed --copy-metadata pydicom --copy-metadata anny \
  --add-data "$PWD/build/site/intus/resources:intus/resources" --hidden-import pyarrow.parquet \
  --exclude-module pytest --exclude-module tkinter \
  packaging/entry.py

app=dist/intus
[ -x "$app/intus" ] || { echo "build.sh: PyInstaller did not produce $app/intus" >&2; exit 1; }
cp packaging/intus.desktop packaging/intus.svg packaging/intus.png "$app/"

# .tar.gz: the folder as it is (run intus/intus; install the desktop entry by hand)
tarball="dist/intus-$VERSION-linux-$ARCH.tar.gz"
tar -C dist -czf "$tarball" intus

# .deb: /opt/intus (the folder), /usr/bin/intus (a link), the desktop entry and the icons
deb_root=build/deb
rm -rf "$deb_root"
mkdir -p "$deb_root/DEBIAN" "$deb_root/opt" "$deb_root/usr/bin" "$deb_root/usr/share/applications" \
  "$deb_root/usr/share/icons/hicolor/scalable/apps" "$deb_root/usr/share/icons/hicolor/256x256/apps"
cp -a "$app" "$deb_root/opt/intus"
ln -s /opt/intus/intus "$deb_root/usr/bin/intus"
cp packaging/intus.desktop "$deb_root/usr/share/applications/intus.desktop"
cp packaging/intus.svg "$deb_root/usr/share/icons/hicolor/scalable/apps/intus.svg"
cp packaging/intus.png "$deb_root/usr/share/icons/hicolor/256x256/apps/intus.png"
size_kb=$(du -sk "$deb_root" | cut -f1)
cat > "$deb_root/DEBIAN/control" <<CONTROL
Package: intus
Version: $VERSION
Architecture: amd64
Maintainer: Intus developers <intus@localhost>
Installed-Size: $size_kb
Depends: libgl1, libegl1, libxkbcommon-x11-0, libxcb-cursor0, libfontconfig1, libdbus-1-3
Section: science
Priority: optional
Description: Anatomy workbench: the inside of a body from its outer shape
 Intus loads DXA and whole-body MRI scans, segments them, fits a 3-D body model and
 predicts the skeleton inside it (PySide6 + VTK desktop application, CPU only).
CONTROL
deb="dist/intus_${VERSION}_amd64.deb"
dpkg-deb --root-owner-group -Zzstd --build "$deb_root" "$deb" >/dev/null  # zstd: xz takes many minutes on 2 GB

echo "build.sh: $(du -sh "$app" | cut -f1) application folder $app"
echo "build.sh: $(du -h "$tarball" | cut -f1) $tarball"
echo "build.sh: $(du -h "$deb" | cut -f1) $deb"
bash packaging/smoke.sh "$app/intus"
