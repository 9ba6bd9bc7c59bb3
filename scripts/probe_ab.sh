#!/bin/bash
# Interleaved A/B timing of linearize_probe builds, for a VM whose speed drifts by 2x over
# minutes: each round runs every build once (12 passes, the fastest pass kept), one after the
# other, and the builds are compared round by round.
#
#   scripts/probe_ab.sh ROUNDS MODE BUILD_A BUILD_B [BUILD_C ...]
#
# BUILD_* are copies of target/release/examples/linearize_probe from the commits to compare;
# MODE is the probe's (0 point, 1 plane, 2 quadric). Prints, per build, the median of the
# rounds' fastest passes and the median of its per-round ratio to BUILD_A.
set -euo pipefail
rounds=$1
mode=$2
shift 2
rows=$(mktemp)
trap 'rm -f "$rows"' EXIT
for _ in $(seq "$rounds"); do
  line=""
  for b in "$@"; do
    t=$("$b" "$mode" 12 2>&1 | grep -o "fastest [0-9.]*" | awk '{print $2}' || true)
    if [ -z "$t" ]; then
      echo "probe_ab: $b printed no timing" >&2
      exit 1
    fi
    line="$line $t"
  done
  echo "$line" >> "$rows"
done
python3 -c '
import statistics as st, sys
rows = [list(map(float, l.split())) for l in open(sys.argv[1]) if l.strip()]
for j, name in enumerate(sys.argv[2:]):
    col = [r[j] for r in rows]
    rat = [r[j] / r[0] for r in rows]
    faster = sum(x < 1 for x in rat)
    print(f"{name}: fastest pass median {st.median(col):.2f} ms (min {min(col):.2f}); "
          f"ratio to the first build {st.median(rat):.3f}, faster in {faster}/{len(rat)} rounds")
' "$rows" "$@"
