//! The DAQ protocol's messages (`postfit.daq.v1`) to and from the device's types:
//! what both ends of it share, the host ([`super::remote::RemoteScanner`]) and the
//! server (`crate::daq::server`).

use postfit_core::control::PidGains;
use postfit_proto::daq as pb;

use super::{DeviceInfo, ScannerError, TrackingLoop};

/// The protocol's DeviceInfo.
pub fn info_to_proto(i: &DeviceInfo) -> pb::DeviceInfo {
    pb::DeviceInfo {
        kind: i.kind.clone(),
        sample_rate_hz: i.sample_rate_hz,
        drive_min_v: i.drive_min_v,
        drive_max_v: i.drive_max_v,
        stroke_min_um: i.stroke_um.0,
        stroke_max_um: i.stroke_um.1,
        y_stroke_min_um: i.y_stroke_um.0,
        y_stroke_max_um: i.y_stroke_um.1,
        resonance_hz: i.resonance_hz,
        damping: i.damping,
        gain_um_per_v: i.gain_um_per_v,
        sensor_bandwidth_hz: i.sensor_bandwidth_hz,
        min_block_samples: i.min_block_samples as u64,
        max_block_samples: i.max_block_samples as u64,
        closed_loop: i.closed_loop,
        tracking: i.tracking,
        queue_blocks: i.queue_blocks as u64,
    }
}

/// The device's DeviceInfo from the protocol's: its kind says it is behind a DAQ
/// server (`remote: simulator`), and a host loop never runs over a link, whatever
/// the server says.
pub fn info_from_proto(i: &pb::DeviceInfo) -> DeviceInfo {
    let size = |v: u64| usize::try_from(v).unwrap_or(usize::MAX);
    DeviceInfo {
        kind: format!("remote: {}", i.kind),
        sample_rate_hz: i.sample_rate_hz,
        drive_min_v: i.drive_min_v,
        drive_max_v: i.drive_max_v,
        stroke_um: (i.stroke_min_um, i.stroke_max_um),
        y_stroke_um: (i.y_stroke_min_um, i.y_stroke_max_um),
        resonance_hz: i.resonance_hz,
        damping: i.damping,
        gain_um_per_v: i.gain_um_per_v,
        sensor_bandwidth_hz: i.sensor_bandwidth_hz,
        min_block_samples: size(i.min_block_samples),
        max_block_samples: size(i.max_block_samples),
        closed_loop: false,
        tracking: i.tracking,
        queue_blocks: size(i.queue_blocks),
    }
}

/// The protocol's tracking loop.
pub fn loop_to_proto(l: &TrackingLoop) -> pb::TrackingLoop {
    pb::TrackingLoop {
        kp_v_per_um: l.gains.kp_v_per_um,
        ki_v_per_um_s: l.gains.ki_v_per_um_s,
        kd_v_s_per_um: l.gains.kd_v_s_per_um,
        derivative_filter_s: l.gains.derivative_filter_s,
        drive_min_v: l.drive_min_v,
        drive_max_v: l.drive_max_v,
        max_step_v: l.max_step_v,
        start_v: l.start_v,
        start_um: l.start_um,
        delay_samples: u32::try_from(l.delay_samples).unwrap_or(u32::MAX),
    }
}

/// The device's tracking loop from the protocol's.
pub fn loop_from_proto(l: &pb::TrackingLoop) -> TrackingLoop {
    TrackingLoop {
        gains: PidGains {
            kp_v_per_um: l.kp_v_per_um,
            ki_v_per_um_s: l.ki_v_per_um_s,
            kd_v_s_per_um: l.kd_v_s_per_um,
            derivative_filter_s: l.derivative_filter_s,
        },
        drive_min_v: l.drive_min_v,
        drive_max_v: l.drive_max_v,
        max_step_v: l.max_step_v,
        start_v: l.start_v,
        start_um: l.start_um,
        delay_samples: l.delay_samples as usize,
    }
}

/// The protocol's failure.
pub fn failure_to_proto(e: &ScannerError) -> pb::Failure {
    use pb::failure::Kind;
    let (kind, message) = match e {
        ScannerError::Underrun(m) => (Kind::Underrun, m),
        ScannerError::LimitHit(m) => (Kind::LimitHit, m),
        ScannerError::Refused(m) | ScannerError::LinkLost(m) => (Kind::Refused, m),
        ScannerError::DeviceLost(m) => (Kind::DeviceLost, m),
    };
    pb::Failure {
        kind: kind as i32,
        message: message.clone(),
    }
}

/// The device's error from the protocol's failure (an unknown kind is a refusal).
pub fn failure_from_proto(f: &pb::Failure) -> ScannerError {
    use pb::failure::Kind;
    let m = format!("{} (the DAQ server)", f.message);
    match Kind::try_from(f.kind).unwrap_or(Kind::Unspecified) {
        Kind::Underrun => ScannerError::Underrun(m),
        Kind::LimitHit => ScannerError::LimitHit(m),
        Kind::DeviceLost => ScannerError::DeviceLost(m),
        Kind::Refused | Kind::Unspecified => ScannerError::Refused(m),
    }
}
