#!/usr/bin/env python3
"""Take one frame on a running postfitd and print what the simulator says of it.

What acquisition software does, in the order it must do it: open WatchStatus *before*
StartFrame (on the virtual clock a frame can be over before a second call arrives),
start the frame, follow the job's events to JOB_ENDED, then fetch the stored frame with
its pixels (a channel raised to receive big messages) and print its truth metrics.

Stubs first (they are generated, never committed), from the repository's root (or
point POSTFIT_STUBS at another directory holding them):

    mkdir -p examples/python/gen
    python -m grpc_tools.protoc -I proto --python_out=examples/python/gen \
        --grpc_python_out=examples/python/gen proto/postfit/v1/scanner.proto

    python examples/python/first_frame.py [--addr HOST:PORT] [--token T] [--ca CA.pem]

Exit status, as postfitctl's:
    0      the frame was stored
    1..16  the gRPC status code of the call that failed (14 UNAVAILABLE also when the
           status stream ended before the job did)
    10     the job FAILED (its error is printed)
    1      the job was CANCELLED (gRPC's CANCELLED)
    64     usage error (a bad flag)
    69     grpcio or the generated stubs cannot be imported (the message says how)
    74     the --ca file cannot be read
    130    Ctrl-C (the job goes on in the daemon)
"""

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, os.environ.get("POSTFIT_STUBS", str(Path(__file__).with_name("gen"))))
try:
    import grpc
    from postfit.v1 import scanner_pb2 as pb
    from postfit.v1 import scanner_pb2_grpc as pb_grpc
except ImportError as e:
    print(f"first_frame.py: {e}: install requirements.txt and generate the stubs (see the top of this file)",
          file=sys.stderr)
    sys.exit(69)

# GetFrame with pixels sends 16 bytes a pixel, up to the daemon's 96 MiB message limit;
# gRPC clients accept 4 MiB by default: a 256 x 256 frame (1 MiB), not a 512 x 512 one.
MAX_MESSAGE_BYTES = 100 * 1024 * 1024


class ArgumentParser(argparse.ArgumentParser):
    """argparse exits 2 on a bad flag, which is gRPC's UNKNOWN: exit 64 as postfitctl."""

    def error(self, message: str):
        self.print_usage(sys.stderr)
        print(f"first_frame.py: usage: {message}", file=sys.stderr)
        sys.exit(64)


def main() -> int:
    ap = ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--addr", default=os.environ.get("POSTFIT_ADDR", "127.0.0.1:50051"),
                    help="the daemon, HOST:PORT (default 127.0.0.1:50051)")
    ap.add_argument("--token", default=os.environ.get("POSTFIT_TOKEN"),
                    help="bearer token, when the daemon has [[auth.tokens]] (operator role)")
    ap.add_argument("--lease", default=os.environ.get("POSTFIT_LEASE", ""),
                    help="control lease id, when one is held")
    ap.add_argument("--ca", help="CA certificate (PEM) of a daemon serving TLS")
    args = ap.parse_args()
    addr = args.addr.removeprefix("http://").removeprefix("https://")

    options = [("grpc.max_receive_message_length", MAX_MESSAGE_BYTES)]
    if args.ca:
        try:
            ca = Path(args.ca).read_bytes()
        except OSError as e:
            print(f"first_frame.py: {args.ca}: {e.strerror}", file=sys.stderr)
            return 74
        creds = grpc.ssl_channel_credentials(root_certificates=ca)
        channel = grpc.secure_channel(addr, creds, options=options)
    else:
        channel = grpc.insecure_channel(addr, options=options)
    metadata = [("authorization", f"Bearer {args.token}")] if args.token else None
    scanner = pb_grpc.ScannerServiceStub(channel)
    job = None
    try:
        status = scanner.GetStatus(pb.GetStatusRequest(), metadata=metadata, timeout=10)
        d = status.device
        print(f"daemon {addr}: {pb.ScannerState.Name(status.state)}, {d.kind} "
              f"({pb.ClockKind.Name(d.clock)}), stroke {d.stroke_min_um:.2f}..{d.stroke_max_um:.2f} um")

        # Subscribe first: once the SNAPSHOT has arrived, no later event can be missed.
        events = scanner.WatchStatus(pb.WatchStatusRequest(), metadata=metadata)
        next(events)
        job = scanner.StartFrame(pb.StartFrameRequest(lease_id=args.lease),
                                 metadata=metadata, timeout=10)
        print(f"started {job.id}")
        phase = None
        for event in events:
            current = event.status.job if event.status.HasField("job") else None
            if current is not None and current.id == job.id:
                word = current.phase.split(" ")[0]
                if word != phase:  # one line per phase: prescan, fit, refine, lead-in, line, ...
                    phase = word
                    print(f"  {current.progress * 100:5.1f} %  {current.phase}")
                if event.kind == pb.EVENT_KIND_JOB_ENDED:
                    job = current
                    break
            elif event.lagged:  # we read too slowly and may have missed JOB_ENDED
                job = scanner.GetJob(pb.GetJobRequest(id=job.id), metadata=metadata, timeout=10)
                if job.state not in (pb.JOB_STATE_QUEUED, pb.JOB_STATE_RUNNING):
                    break
        else:
            print(f"the status stream ended before {job.id} did (daemon stopping?)", file=sys.stderr)
            return grpc.StatusCode.UNAVAILABLE.value[0]
        events.cancel()
        if job.state != pb.JOB_STATE_DONE:
            print(f"{job.id} {pb.JobState.Name(job.state)}: {job.error}", file=sys.stderr)
            return 1 if job.state == pb.JOB_STATE_CANCELLED else 10

        frame = scanner.GetFrame(pb.GetFrameRequest(id=job.frame_id, include_pixels=True),
                                 metadata=metadata, timeout=60)
        heights_nm = [h * 1e3 for h in frame.trace_um]
        print(f"{frame.id}: {frame.pixels} x {frame.lines} px, {frame.settings.range_um:g} um at "
              f"{frame.served_line_rate_hz:g} lines/s, {frame.duration_s:.2f} s of device time; "
              f"trace {len(heights_nm)} values, {min(heights_nm):.1f}..{max(heights_nm):.1f} nm")
        for w in frame.warnings:
            print(f"  warning: {w}")
        if frame.HasField("truth"):
            t = frame.truth
            print(f"truth: position error {t.rms_error_pct:.3f} % RMS ({t.rms_error_nm:.1f} nm), "
                  f"{t.max_error_pct:.3f} % max; noise {t.noise_rms_nm:.2f} nm, "
                  f"ringing {t.ringing_rms_nm:.2f} nm")
        print("files (daemon side): " + ", ".join(frame.files))
        return 0
    except grpc.RpcError as e:
        print(f"first_frame.py: {e.code().name}: {e.details()}", file=sys.stderr)
        return e.code().value[0]
    except KeyboardInterrupt:
        if job is not None:
            print(f"\ninterrupted: {job.id} goes on in the daemon (postfitctl job cancel {job.id})",
                  file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
