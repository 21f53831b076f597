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

fn main() -> Result<(), Box<dyn std::error::Error>> {
    for proto in PROTOS {
        println!("cargo:rerun-if-changed={proto}");
    }
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    let fds = protox::compile(PROTOS, [PROTO_ROOT])?;
    std::fs::write(out_dir.join("postfit_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .compile_fds(fds)?;
    Ok(())
}
