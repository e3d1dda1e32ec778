#!/usr/bin/env bash
# An isolated LeRobot for checking our LeRobot exports (tests/test_export_lerobot.py), beside the
# project's venv, never inside it: lerobot 0.4.4 (the newest for Python 3.11; 0.5 and later need
# 3.12 and use its syntax, though 0.6.1 reads the same dataset format, v3.0) pins torch<2.11 and
# torchvision<0.26, and the project pins torch 2.14.1 / torchvision 0.29.1. So lerobot and the few
# packages its dataset loading imports go, without their dependencies, into one folder that a check
# puts first on PYTHONPATH, and the project venv's own torch runs them. No second torch is fetched;
# pyarrow and pandas come from the venv too (the lerobot-export extra, which must be installed first).
#
#   bash tools/lerobot-env.sh [PYTHON] [TARGET]     defaults: .venv/bin/python, .venv/lerobot-env
#   PYTHONPATH=TARGET/site LD_LIBRARY_PATH=TARGET/ffmpeg:TARGET/site/av.libs PYTHON your_check.py
#
# Video: LeRobot's "pyav" backend calls torchvision.io.VideoReader, which torchvision 0.29 no longer
# has, so frames are decoded by its default backend, torchcodec. torchcodec loads the system's FFmpeg
# (libavutil.so.N ...); instead of installing one, TARGET/ffmpeg holds links under those names to the
# FFmpeg 7 that PyAV's wheel ships (av.libs). Cached: a second run with the same pins does nothing.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
python="${1:-$repo/.venv/bin/python}"
target="${2:-$repo/.venv/lerobot-env}"
pins=(
  lerobot==0.4.4 datasets==4.8.5 huggingface_hub==0.35.3 accelerate==1.12.0
  dill==0.4.1 xxhash==4.1.0 multiprocess==0.70.19 httpx==0.29.0 httpcore==1.0.9 h11==0.16.0
  av==15.1.0 torchcodec==1.0.0
)
stamp="$target/pins.txt"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "${pins[*]}" ]; then
  exit 0
fi
if ! "$python" -c 'import pyarrow, pandas' 2>/dev/null; then
  echo "lerobot-env: $python lacks pyarrow/pandas: pip install -e '.[lerobot-export]' first" >&2
  exit 1
fi
# Built beside the target and renamed into place: an interrupted install leaves no half environment.
work="$(mktemp -d "${target}.partial-XXXXXX")"
trap 'rm -rf "$work"' EXIT
"$python" -m pip install --quiet --disable-pip-version-check --no-deps --target "$work/site" "${pins[@]}"
mkdir "$work/ffmpeg"
for lib in "$work"/site/av.libs/lib{avutil,avcodec,avformat,avdevice,avfilter,swscale,swresample}-*.so.*; do
  name="$(basename "$lib")"
  # libavutil-a63ffd27.so.59.39.100 -> libavutil.so.59 (the name torchcodec asks the loader for)
  soname="$(echo "$name" | sed -E 's/^(lib[a-z]+)-[0-9a-f]+\.so\.([0-9]+).*/\1.so.\2/')"
  ln -s "../site/av.libs/$name" "$work/ffmpeg/$soname"
done
echo "${pins[*]}" > "$work/pins.txt"
rm -rf "$target"
mv "$work" "$target"
trap - EXIT
