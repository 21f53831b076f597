#!/bin/bash
# Run from the repository after `cargo build --release --bins` (B= to point elsewhere);
# writes each frame's JSON, the status and the logs into /tmp/rbench, and prints a
# table. Real-time postfit frames, 256 x 32, at 4 and 10 lines/s: in-process, through
# a DAQ server over a 2 ± 1 ms link, and the same link under mutual TLS (a CA and
# certificates made here with openssl).
set -u
B=${B:-target/release}
out=/tmp/rbench; rm -rf $out; mkdir -p $out/pki
pki=$out/pki
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 1 -subj /CN=bench-ca \
  -keyout $pki/ca.key -out $pki/ca.pem 2>/dev/null
for who in daq host; do
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj /CN=$who \
    -keyout $pki/$who.key -out $pki/$who.csr 2>/dev/null
  printf 'subjectAltName=DNS:%s\nextendedKeyUsage=%s\n' $who \
    "$([ $who = daq ] && echo serverAuth || echo clientAuth)" > $pki/$who.ext
  openssl x509 -req -in $pki/$who.csr -CA $pki/ca.pem -CAkey $pki/ca.key -CAcreateserial \
    -days 1 -extfile $pki/$who.ext -out $pki/$who.pem 2>/dev/null
done
for rate in 4 10; do
 for backend in simulator remote remote-tls; do
  d=$(mktemp -d)
  kind=$backend; scheme=http; tls_server=(); tls_host=()
  if [ $backend = remote-tls ]; then
    kind=remote; scheme=https
    tls_server=(--tls-cert $pki/daq.pem --tls-key $pki/daq.key --tls-client-ca $pki/ca.pem)
    tls_host=(POSTFIT_REMOTE__TLS_CA=$pki/ca.pem POSTFIT_REMOTE__TLS_DOMAIN=daq
              POSTFIT_REMOTE__TLS_CERT=$pki/host.pem POSTFIT_REMOTE__TLS_KEY=$pki/host.key)
  fi
  if [ $kind = remote ]; then
    $B/postfit-sim daq-server --listen 127.0.0.1:50161 --latency-ms 2 --jitter-ms 1 --seed 1 \
      ${tls_server[@]+"${tls_server[@]}"} 2> $out/server-$backend-$rate.log &
    spid=$!; sleep 0.5
  fi
  env ${tls_host[@]+"${tls_host[@]}"} POSTFIT_DEVICE__KIND=$kind POSTFIT_REMOTE__ADDRESS=$scheme://127.0.0.1:50161 \
  POSTFIT_DEVICE__CLOCK=realtime \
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
  n=0
  for id in $(grep -o '"frame-[0-9]*"' $out/list-$backend-$rate.json | tr -d '"' | sort -u); do
    n=$((n + 1))
    $B/postfitctl --addr 127.0.0.1:50191 --json frames get $id > $out/frame-$backend-$rate-$n.json 2>&1
  done
  kill -INT $dpid; wait $dpid
  if [ $kind = remote ]; then kill -INT $spid; wait $spid; fi
  rm -rf $d
 done
done
python3 - $out <<'PY'
import json, os, sys
out = sys.argv[1]
print("| line rate | backend | frame 1 RMS | frame 2 RMS | noise (frame 2) | underruns | worst lateness |")
print("|---|---|---|---|---|---|---|")
for rate in (4, 10):
    for backend in ("simulator", "remote", "remote-tls"):
        def frame(n):
            p = f"{out}/frame-{backend}-{rate}-{n}.json"
            return json.load(open(p))["truth"] if os.path.exists(p) else None
        f1, f2 = frame(1), frame(2)
        status = json.load(open(f"{out}/status-{backend}-{rate}.json"))
        log = open(f"{out}/server-{backend}-{rate}.log").read() if backend != "simulator" else ""
        underruns = "—" if backend == "simulator" else str(log.count("underrun"))
        rms = lambda f: f"{f['rmsErrorPct']:.4f} %" if f else "FAILED"
        noise = f"{f2['noiseRmsNm']:.2f} nm" if f2 else "—"
        print(f"| {rate} lines/s | {backend} | {rms(f1)} | {rms(f2)} | {noise} | {underruns} | {status.get('maxLatenessS', 0) * 1e3:.1f} ms |")
PY
