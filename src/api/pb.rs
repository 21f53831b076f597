//! The generated gRPC code of `proto/postfit/v1/scanner.proto`, quarantined here.
#![allow(missing_docs, clippy::all, clippy::pedantic)]

tonic::include_proto!("postfit.v1");

/// The encoded descriptor set of the proto files, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/postfit_descriptor.bin"));
