#!/usr/bin/env bash
# Parity on inputs the fixtures do not hold: six 320x180 views cut from the default map
# (2 m/px, bilinear, as the fixtures were made) at other places. imgaug 0.4.0 augments them
# at 100 seeds to make a reference, then uavnav's outputs at 30 seeds are checked against it
# with ../shared/tools/augment_stats.py. Needs the default map (scripts/fetch_data.sh) and
# gdal_translate; imgaug comes from benchmark/imgaug_env.sh. Publishes
# docs/results/augment-unseen.md (benchmark/publish.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
publish_command="bash benchmark/augment_unseen.sh"
shared=${SHARED:-../shared}
map=data/maps/DC_rgb.tif
[ -f "$map" ] || { echo "augment_unseen: $map is missing; run scripts/fetch_data.sh" >&2; exit 2; }
venv=$(bash benchmark/imgaug_env.sh)
cargo build --release --quiet
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/inputs"
i=0
# Source windows of 160x90 map pixels (4 m/px) upsampled to 320x180.
for window in "100 200" "700 300" "1200 900" "300 1500" "900 1600" "500 1000"; do
  set -- $window
  gdal_translate -q -of PNG -b 1 -b 2 -b 3 -srcwin "$1" "$2" 160 90 -outsize 320 180 -r bilinear \
    "$map" "$work/inputs/view$i.png"
  i=$((i + 1))
done
rm -f "$work"/inputs/*.aux.xml
"$venv/bin/python" - "$work/inputs" "$work/imgaug" <<'PY'
import sys, pathlib, numpy as np
from PIL import Image
import imgaug.augmenters as iaa
inputs, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
make = {"rain": lambda s: iaa.Rain(seed=s), "snow": lambda s: iaa.Snowflakes(seed=s), "fog": lambda s: iaa.Fog(seed=s),
        "bright": lambda s: iaa.imgcorruptlike.Brightness(seed=s), "cutout": lambda s: iaa.Cutout(size=0.2, seed=s)}
for kind, new in make.items():
    (out / kind).mkdir(parents=True)
    for path in sorted(inputs.glob("*.png")):
        image = np.asarray(Image.open(path).convert("RGB"))
        for seed in range(1000, 1100):
            Image.fromarray(new(seed).augment_image(image)).save(out / kind / f"{path.stem}__{seed}.png")
PY
python3 "$shared/tools/augment_stats.py" summarize --inputs "$work/inputs" --outputs "$work/imgaug" > "$work/reference.json"
./target/release/uavnav augment --kind all --seeds 0..30 --inputs "$work/inputs" --out "$work/uavnav" > /dev/null
status=0
python3 "$shared/tools/augment_stats.py" check --reference "$work/reference.json" --inputs "$work/inputs" \
    --outputs "$work/uavnav" >"$work/check.txt" 2>&1 || status=$?
cat "$work/check.txt"
page=$(set -e  # built first, so that a failing step publishes nothing
{
    echo "Six 320x180 views cut from the default map; imgaug 0.4.0 at seeds 1000-1099 makes the"
    echo "reference, uavnav at seeds 0-29 is checked against it (\`augment_stats.py check\`, exit $status):"
    echo
    echo '```'
    cat "$work/check.txt"
    echo '```'
})
publish augment-unseen "Augmentation parity on views the fixtures do not hold" <<<"$page"
exit "$status"
