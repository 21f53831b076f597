//! The generated gRPC code of `proto/postfit/v1/` (`scanner.proto`, `simulator.proto`;
//! package `postfit.v1`),
//! quarantined in its own crate: the daemon, `postfitctl` and `postfit-sim` share it,
//! and nothing here has logic of its own.
#![allow(missing_docs, clippy::all, clippy::pedantic)]

tonic::include_proto!("postfit.v1");

/// The DAQ protocol (`proto/postfit/daq/v1/daq.proto`, package `postfit.daq.v1`): how
/// postfitd drives a scanner behind a DAQ server.
pub mod daq {
    tonic::include_proto!("postfit.daq.v1");

    /// The encoded descriptor set of the DAQ protocol, for a DAQ server's reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/postfit_daq_descriptor.bin"));
}

/// The encoded descriptor set of the proto files, for server reflection and for
/// clients that print messages as proto3 JSON.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/postfit_descriptor.bin"));

/// Largest message the daemon sends or accepts, 100 MiB: the largest frame's pixels as
/// doubles (96 MiB, 2048 × 3072) and [`MESSAGE_RESERVE_BYTES`] for the rest of the
/// answer. Part of the contract: clients reading big frames with `GetFrame` raise
/// their own receive limit to this (or use `WatchFrame`, one line a message).
pub const MAX_MESSAGE_BYTES: usize = 100 * 1024 * 1024;

/// What a GetFrame answer may take beside its pixels (metadata, fit, warnings, the
/// per-line monitor figures), within [`MAX_MESSAGE_BYTES`]: the frame-size bound
/// leaves it free.
pub const MESSAGE_RESERVE_BYTES: usize = 4 * 1024 * 1024;
