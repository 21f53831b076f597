//! The generated gRPC code of `proto/postfit/v1/scanner.proto` (package `postfit.v1`),
//! quarantined in its own crate: the daemon, `postfitctl` and `postfit-sim` share it,
//! and nothing here has logic of its own.
#![allow(missing_docs, clippy::all, clippy::pedantic)]

tonic::include_proto!("postfit.v1");

/// The encoded descriptor set of the proto files, for server reflection and for
/// clients that print messages as proto3 JSON.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/postfit_descriptor.bin"));

/// Largest message the daemon sends or accepts: a 2048 × 2048 frame's pixels as
/// doubles fit. Part of the contract: clients reading big frames with `GetFrame`
/// raise their own receive limit to this (or use `WatchFrame`, one line a message).
pub const MAX_MESSAGE_BYTES: usize = 96 * 1024 * 1024;
