#!/usr/bin/env bash
# CLI contract of nrslam_stereo_slam (CTest nrslam_stereo_slam_cli): bad options exit 2 with a
# message naming the option; a short rendered run with --blank-frames writes the documented files
# and fields, the blanked frames are lost ("depth missing") and tracking resumes after them.
#   stereo_slam_cli.sh PATH/TO/nrslam_stereo_slam
set -uo pipefail
bin=$1
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
fail() { echo "FAIL: $*" >&2; exit 1; }

for args in "--keyframes -1" "--keyframes x" "--blank-frames 5" "--blank-frames 4:2" "--blank-frames -1:3" \
            "--blank-frames a:b" "--blank-frames :" "--no-such-option 1"; do
  # shellcheck disable=SC2086
  "$bin" $args --out "$tmp/bad" --quiet >"$tmp/stdout" 2>"$tmp/stderr"
  rc=$?
  [ "$rc" -eq 2 ] || fail "'$args' exited $rc, expected 2"
  opt=${args%% *}
  grep -q -- "$opt" "$tmp/stderr" || fail "'$args': the message does not name $opt: $(cat "$tmp/stderr")"
done

out=$tmp/run
"$bin" --backend cpu --sim-frames 8 --blank-frames 3:4 --keyframes 4 --mosaic off --quiet --out "$out" >"$tmp/stdout" 2>"$tmp/stderr" ||
  fail "the run failed: $(cat "$tmp/stderr")"
for f in trajectory.txt summary.json frames.csv; do [ -s "$out/$f" ] || fail "$f missing or empty"; done
head -1 "$out/frames.csv" | grep -q '^index,timestamp,status,ms,matches,inliers,nodes,refine_initial_cost,refine_final_cost,error_mm,points_in_view,position_error_mm,reason,reference,relocalised$' ||
  fail "frames.csv header: $(head -1 "$out/frames.csv")"
[ "$(grep -vc '^#' "$out/trajectory.txt")" -eq 8 ] || fail "trajectory.txt does not have 8 poses"
# Status per frame (column 3) and the reason of the blanked ones.
status=$(awk -F, 'NR > 1 {printf "%s ", $3}' "$out/frames.csv")
[ "$status" = "ok ok ok lost lost ok ok ok " ] || fail "statuses: $status"
[ "$(grep -c 'depth missing' "$out/frames.csv")" -eq 2 ] || fail "the blanked frames are not 'depth missing'"
# Frame 5 is matched against frame 2, the last tracked frame (the reference column, second to last).
ref5=$(awk -F, 'NR == 7 {print $(NF - 1)}' "$out/frames.csv")
[ "$ref5" = "2" ] || fail "frame 5's reference is '$ref5', expected 2"
for key in '"status_counts": {"ok": 6, "degraded": 0, "lost": 2}' '"relocalised_frames": 0' '"relocalisation_keyframes": 4' \
           '"tracking_error_mm"' '"ate_mm"'; do
  grep -q -- "$key" "$out/summary.json" || fail "summary.json lacks $key"
done
echo "nrslam_stereo_slam CLI: OK"
