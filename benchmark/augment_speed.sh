#!/usr/bin/env bash
# ms per 320x180 frame of each effect on one core: uavnav against imgaug 0.4.0 on the same
# inputs and machine, in one run, with the ratio. imgaug is installed into a throwaway venv
# under data/ (it needs numpy < 1.24); pass --no-imgaug to print imgaug's figures from the
# issue instead (rain 16.0, snow 12.3, fog 8.8, bright 28.8, cutout 0.24 ms).
# Publishes docs/results/augment-speed.md (benchmark/publish.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
source benchmark/publish.sh
publish_command="bash benchmark/augment_speed.sh${1:+ $1}"
shared=${SHARED:-../shared}
cargo build --release --quiet --example augment_speed
ours=$(taskset -c 0 ./target/release/examples/augment_speed "$shared/fixtures/augment/inputs" 30 | tail -n +2)

if [ "${1:-}" = "--no-imgaug" ]; then
  theirs=$'rain 16.0\nsnow 12.3\nfog 8.8\nbright 28.8\ncutout 0.24'
  source_note="imgaug figures quoted by the issue"
else
  venv=$(bash benchmark/imgaug_env.sh)
  theirs=$(taskset -c 0 "$venv/bin/python" - "$shared/fixtures/augment/inputs" <<'PY' 2>/dev/null
import sys, time, pathlib, numpy as np
from PIL import Image
import imgaug.augmenters as iaa
images = [np.asarray(Image.open(p).convert("RGB")) for p in sorted(pathlib.Path(sys.argv[1]).glob("*.png"))]
augs = {"rain": iaa.Rain(), "snow": iaa.Snowflakes(), "fog": iaa.Fog(), "bright": iaa.imgcorruptlike.Brightness(), "cutout": iaa.Cutout(size=0.2)}
for kind, aug in augs.items():
    n, t = 0, 0.0
    for seed in range(10):
        a = aug.deepcopy(); a.seed_(seed)
        for im in images:
            s = time.perf_counter(); a.augment_image(im); t += time.perf_counter() - s; n += 1
    print(kind, 1e3 * t / n)
PY
)
  source_note="imgaug 0.4.0 measured now"
fi
table=$({
echo "ms per 320x180 frame on the six fixture inputs (\`../shared/fixtures/augment/inputs\`), one core."
echo
echo "| kind | uavnav ms/frame | imgaug ms/frame | speed-up | target |"
echo "|---|---|---|---|---|"
join <(sort <<<"$ours") <(sort <<<"$theirs") | while read -r kind a b; do
  python3 -c "
a, b, k = $a, $b, '$kind'
need = 1.0 if k == 'cutout' else 10.0
print(f'| {k} | {a:.3f} | {b:.2f} | {b / a:.1f}x | {need:.0f}x: {\"met\" if b / a >= need else \"MISSED\"} |')"
done
echo
echo "($source_note; one core)"
})
echo "$table"
# Only a run that measured imgaug is published; --no-imgaug quotes figures from elsewhere.
if [ "${1:-}" != "--no-imgaug" ]; then
  publish augment-speed "Augmentation speed: uavnav against imgaug 0.4.0" <<<"$table"
fi
