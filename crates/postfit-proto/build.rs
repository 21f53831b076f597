//! Compiles `proto/` (at the workspace root) with the pure-Rust `protox` (no system
//! `protoc`), generates the tonic/prost code into OUT_DIR, and writes the encoded
//! descriptor set that server reflection serves (tonic's `compile_fds` does not
//! write it).

use std::path::PathBuf;

use protox::prost::Message;

const PROTO_ROOT: &str = "../../proto";
const PROTOS: &[&str] = &[
    "../../proto/postfit/v1/scanner.proto",
    "../../proto/postfit/v1/simulator.proto",
];

/// The DAQ protocol, versioned on its own, with a descriptor set of its own (the
/// daemon's reflection does not list it; `postfit-sim daq-server` serves it).
const DAQ_PROTOS: &[&str] = &["../../proto/postfit/daq/v1/daq.proto"];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    for proto in PROTOS.iter().chain(DAQ_PROTOS) {
        println!("cargo:rerun-if-changed={proto}");
    }
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    for (protos, descriptor) in [
        (PROTOS, "postfit_descriptor.bin"),
        (DAQ_PROTOS, "postfit_daq_descriptor.bin"),
    ] {
        let fds = protox::compile(protos, [PROTO_ROOT])?;
        std::fs::write(out_dir.join(descriptor), fds.encode_to_vec())?;
        tonic_prost_build::configure()
            .build_client(true)
            .build_server(true)
            .compile_fds(fds)?;
    }
    Ok(())
}
