//! The daemon's integration tests, one binary (as ripgrep keeps its own): each module
//! starts the real daemon on `127.0.0.1:0` with the virtual clock and a temporary data
//! directory through [`common`], drives it through its public gRPC API (or runs the
//! `postfitd` binary), and shuts it down at the end; `device_thread` and `slew` run the
//! device thread alone, on the recording backend.

mod common;

mod auth;
mod backend_seam;
mod bad_input;
mod connections;
mod crash;
mod daemon;
mod dashboard;
mod device_thread;
mod drive_modes;
mod failed_prescan;
mod faults;
mod frame_index;
mod gsf_store;
mod lab_records;
mod layers;
mod list_frames;
mod metrics;
mod postfitd;
mod preview;
mod properties;
mod remote;
mod slew;
mod slow_save;
mod storage_faults;
mod streams;
mod y_offset;
