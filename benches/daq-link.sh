#!/bin/bash
# Run from the repository after `cargo build --release --bins` (B= to point elsewhere);
# writes each frame's JSON, the status and the logs into /tmp/rbench.
# Realtime postfit frames, 256 x 32, in-process vs remote through a 2 ± 1 ms link.
set -u
B=${B:-target/release}
out=/tmp/rbench; rm -rf $out; mkdir -p $out
for rate in 4 10; do
 for backend in simulator remote; do
  d=$(mktemp -d)
  if [ $backend = remote ]; then
    $B/postfit-sim daq-server --listen 127.0.0.1:50161 --latency-ms 2 --jitter-ms 1 --seed 1 2> $out/server-$rate.log &
    spid=$!; sleep 0.5
  fi
  POSTFIT_DEVICE__KIND=$backend POSTFIT_REMOTE__ADDRESS=http://127.0.0.1:50161 POSTFIT_DEVICE__CLOCK=realtime \
  POSTFIT_SERVER__LISTEN=127.0.0.1:50191 POSTFIT_METRICS__LISTEN=127.0.0.1:0 POSTFIT_STORAGE__DATA_DIR=$d \
  POSTFIT_SCAN__LINES=32 POSTFIT_SCAN__PIXELS=256 POSTFIT_SCAN__LINE_RATE_HZ=$rate \
    $B/postfitd > $out/daemon-$backend-$rate.log 2>&1 &
  dpid=$!
  for i in $(seq 1 100); do $B/postfitctl --addr 127.0.0.1:50191 status >/dev/null 2>&1 && break; sleep 0.1; done
  for f in 1 2; do
    $B/postfitctl --addr 127.0.0.1:50191 --json frame start --watch > $out/job-$backend-$rate-$f.json 2>&1
  done
  $B/postfitctl --addr 127.0.0.1:50191 --json frames list > $out/list-$backend-$rate.json 2>&1
  $B/postfitctl --addr 127.0.0.1:50191 --json status > $out/status-$backend-$rate.json 2>&1
  for id in $(grep -o '"frame-[0-9]*"' $out/list-$backend-$rate.json | tr -d '"' | sort -u); do
    $B/postfitctl --addr 127.0.0.1:50191 --json frames get $id > $out/frame-$backend-$rate-$id.json 2>&1
  done
  kill -INT $dpid; wait $dpid
  if [ $backend = remote ]; then kill -INT $spid; wait $spid; fi
  rm -rf $d
 done
done
echo done
