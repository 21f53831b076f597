//! One function per command: build the request, make the call, print the answer.

use std::io::Read as _;
use std::path::Path;

use super::args::{
    ChannelArg, Cli, ColormapArg, Command, ControlCommand, FaultCommand, FitCommand, FrameCommand,
    FramesCommand, FramesGet, JobCommand, OnOff, SettingsCommand, SimCommand,
};
use super::client::{self, Clients};
use super::error::CtlError;
use super::output::Out;
use super::watch::{self, JobStart};
use super::{fit_file, human};
use crate::frame_png::{self, Colormap, FrameChannel};
use postfit_gsf::{self as gsf, GsfImage};
use postfit_proto as pb;

/// Runs the command of `cli`, printing to `out`.
///
/// # Errors
/// Whatever stopped it; [`CtlError::exit_code`] gives the exit status.
pub async fn run(cli: Cli, out: &Out) -> Result<(), CtlError> {
    let has_ca = cli.ca.is_some();
    let addr = client::normalize_addr(&cli.addr, has_ca)?;
    match run_command(cli, out).await {
        Ok(()) => Ok(()),
        Err(e) => Err(client::diagnose(e, &addr, has_ca).await),
    }
}

/// [`run`] before transport failures are diagnosed.
async fn run_command(mut cli: Cli, out: &Out) -> Result<(), CtlError> {
    // Usage errors before any connection.
    match &mut cli.command {
        Command::Control(ControlCommand::Renew { id, .. }) => {
            *id = Some(lease_arg(id.take(), cli.lease.as_deref(), "renew")?);
        }
        Command::Control(ControlCommand::Release { id, force: false }) => {
            *id = Some(lease_arg(id.take(), cli.lease.as_deref(), "release")?);
        }
        Command::Frames(FramesCommand::Get(FramesGet {
            png: Some(path), ..
        })) => {
            check_png_name(path)?;
        }
        _ => {}
    }
    let mut c = client::connect(&cli.addr, cli.ca.as_deref(), cli.token.as_deref()).await?;
    let lease_id = cli.lease.clone().unwrap_or_default();
    match cli.command {
        Command::Status => {
            let status = c.scanner.get_status(pb::GetStatusRequest {}).await?;
            out.message(status.get_ref(), human::status)
        }
        Command::Whoami => {
            let identity = c.scanner.get_identity(pb::GetIdentityRequest {}).await?;
            out.message(identity.get_ref(), human::identity)
        }
        Command::Watch => watch::watch_status(&mut c, out).await,
        Command::Telemetry { rate_hz } => watch::watch_telemetry(&mut c, rate_hz, out).await,
        Command::Settings(SettingsCommand::Get) => {
            let s = c
                .scanner
                .get_scan_settings(pb::GetScanSettingsRequest {})
                .await?;
            out.message(s.get_ref(), human::settings)
        }
        Command::Settings(SettingsCommand::Set(set)) => {
            let request = pb::UpdateScanSettingsRequest {
                settings: Some(set.to_pb()),
                lease_id,
            };
            let s = c.scanner.update_scan_settings(request).await?;
            out.message(s.get_ref(), human::settings)
        }
        Command::Settings(SettingsCommand::Preview(set)) => {
            let request = pb::PreviewScanSettingsRequest {
                settings: Some(set.to_pb()),
            };
            let p = c.scanner.preview_scan_settings(request).await?;
            out.message(p.get_ref(), human::settings_preview)
        }
        Command::Prescan { watch } => {
            start_job(&mut c, JobStart::Prescan, watch, lease_id, out).await
        }
        Command::Frame(FrameCommand::Start { watch, drive_mode }) => {
            let mode = drive_mode.map_or(pb::DriveMode::Unspecified, Into::into) as i32;
            start_job(&mut c, JobStart::Frame(mode), watch, lease_id, out).await
        }
        Command::Fit(FitCommand::Get) => {
            let fit = c.scanner.get_fit(pb::GetFitRequest {}).await?;
            out.message(fit.get_ref(), human::fit)
        }
        Command::Fit(FitCommand::Set { file, lock }) => {
            let parsed = read_fit_file(&file)?;
            let request = pb::SetFitRequest {
                forward: Some(pb::Polynomial {
                    coefficients: parsed.forward,
                }),
                backward: Some(pb::Polynomial {
                    coefficients: parsed.backward,
                }),
                lock,
                lease_id,
            };
            let fit = c.scanner.set_fit(request).await?;
            out.message(fit.get_ref(), human::fit)
        }
        Command::Frames(FramesCommand::List(args)) => {
            if let (Some(since), Some(until)) = (&args.since, &args.until)
                && (until.seconds, until.nanos) <= (since.seconds, since.nanos)
            {
                return Err(CtlError::Usage(format!(
                    "--until ({until}) is not after --since ({since}): no frame could match"
                )));
            }
            let filter = pb::ListFramesRequest {
                drive_mode: args
                    .drive_mode
                    .map_or(pb::DriveMode::Unspecified, Into::into)
                    as i32,
                created_after: args.since,
                created_before: args.until,
                ..Default::default()
            };
            let list = list_frames(&mut c, args.limit, &filter).await?;
            out.message(&list, human::frames)
        }
        Command::Frames(FramesCommand::Get(args)) => frames_get(&mut c, &args, out).await,
        Command::Frames(FramesCommand::Watch { id }) => {
            let mut lines = c
                .scanner
                .watch_frame(pb::WatchFrameRequest {
                    id: id.unwrap_or_default(),
                })
                .await?
                .into_inner();
            while let Some(line) = lines.message().await? {
                out.message(&line, |l| {
                    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
                    format!(
                        "{}  line {:>4}/{}  mean height trace {:8.2} nm  retrace {:8.2} nm",
                        l.frame_id,
                        l.line + 1,
                        l.lines,
                        1e3 * mean(&l.trace_um),
                        1e3 * mean(&l.retrace_um)
                    )
                })?;
            }
            Ok(())
        }
        Command::Fit(FitCommand::Prescan { id }) => {
            let p = c
                .scanner
                .get_prescan(pb::GetPrescanRequest {
                    id: id.unwrap_or_default(),
                })
                .await?;
            out.message(p.get_ref(), human::prescan)
        }
        Command::Job(JobCommand::Get { id }) => {
            let job = c.scanner.get_job(pb::GetJobRequest { id }).await?;
            out.message(job.get_ref(), human::job)
        }
        Command::Job(JobCommand::Cancel { id }) => {
            let job = c
                .scanner
                .cancel_job(pb::CancelJobRequest { id, lease_id })
                .await?;
            out.message(job.get_ref(), human::job)
        }
        Command::Control(ControlCommand::Acquire { holder, duration_s }) => {
            let request = pb::AcquireControlRequest { holder, duration_s };
            let lease = c.scanner.acquire_control(request).await?;
            out.message(lease.get_ref(), human::lease)
        }
        Command::Control(ControlCommand::Renew { id, duration_s }) => {
            let request = pb::RenewControlRequest {
                lease_id: id.unwrap_or_default(),
                duration_s,
            };
            let lease = c.scanner.renew_control(request).await?;
            out.message(lease.get_ref(), human::lease)
        }
        Command::Control(ControlCommand::Release { id, force }) => {
            let id = id.unwrap_or_default();
            let request = pb::ReleaseControlRequest {
                lease_id: id.clone(),
                force,
            };
            let r = c.scanner.release_control(request).await?;
            out.message(r.get_ref(), |_| {
                if force {
                    "released the lease in force (forced)".to_string()
                } else {
                    format!("released {id}")
                }
            })
        }
        Command::Fault(FaultCommand::Clear) => {
            let request = pb::ClearFaultRequest { lease_id };
            let status = c.scanner.clear_fault(request).await?;
            out.message(status.get_ref(), human::status)
        }
        Command::Sim(SimCommand::Fault { fault, at_phase }) => {
            let asked = pb::SimFault::from(fault) as i32;
            let request = pb::InjectFaultRequest {
                fault: asked,
                at_phase: at_phase.clone().unwrap_or_default(),
                lease_id,
            };
            let r = c.simulator.inject_fault(request).await?;
            out.message(r.get_ref(), |r| match &at_phase {
                // Armed: the answer is the fault in force now, not the one armed.
                Some(phase) => format!(
                    "armed                 {} when a job next enters {phase}\nfault now             {}",
                    human::sim_fault_name(asked),
                    human::sim_fault_name(r.fault)
                ),
                None => format!("fault                 {}", human::sim_fault_name(r.fault)),
            })
        }
        Command::Sim(SimCommand::Drift { state }) => {
            let request = pb::SetDriftRequest {
                enabled: state == OnOff::On,
                lease_id,
            };
            let r = c.simulator.set_drift(request).await?;
            out.message(r.get_ref(), |r| {
                format!(
                    "drift                 {}",
                    if r.enabled { "on" } else { "off" }
                )
            })
        }
        Command::Sim(SimCommand::Truth { frame_id }) => {
            let request = pb::GetFrameTruthRequest { id: frame_id };
            let truth = c.simulator.get_frame_truth(request).await?;
            out.message(truth.get_ref(), human::truth)
        }
        Command::Sim(SimCommand::Advance { seconds }) => {
            let request = pb::AdvanceClockRequest { seconds, lease_id };
            let r = c.simulator.advance_clock(request).await?;
            out.message(r.get_ref(), |r| {
                format!("device time (s)       {:.3}", r.device_time_s)
            })
        }
    }
}

/// The lease id of `control renew|release`: the one given, else `--lease` /
/// `POSTFIT_LEASE` (what `control acquire` says to export).
fn lease_arg(id: Option<String>, lease: Option<&str>, what: &str) -> Result<String, CtlError> {
    id.or_else(|| lease.map(str::to_owned))
        .filter(|id| !id.trim().is_empty())
        .ok_or_else(|| {
            CtlError::Usage(format!(
                "control {what} needs the lease id: give it as ID, or set --lease / POSTFIT_LEASE \
                 (`postfitctl control acquire` prints it)"
            ))
        })
}

/// `--png FILE`: only PNG is written, so the name must say `.png`.
fn check_png_name(path: &Path) -> Result<(), CtlError> {
    let png = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if png {
        Ok(())
    } else {
        Err(CtlError::Usage(format!(
            "--png {}: only PNG pictures are written; give a file name ending in .png",
            path.display()
        )))
    }
}

/// `prescan` / `frame start`, with or without `--watch`.
async fn start_job(
    c: &mut Clients,
    start: JobStart,
    follow: bool,
    lease_id: String,
    out: &Out,
) -> Result<(), CtlError> {
    if follow {
        let job = watch::start_and_follow(c, start, lease_id, out).await?;
        if out.json {
            // The last event printed already says how the job ended.
            return Ok(());
        }
        out.text(&human::job(&job))?;
        if start == JobStart::Prescan && !job.prescan_id.is_empty() {
            // How the prescan and its refinement went.
            let p = c
                .scanner
                .get_prescan(pb::GetPrescanRequest {
                    id: job.prescan_id.clone(),
                })
                .await?;
            out.text("")?;
            out.text(&human::prescan(p.get_ref()))?;
        }
        return Ok(());
    }
    let job = match start {
        JobStart::Frame(drive_mode) => {
            c.scanner
                .start_frame(pb::StartFrameRequest {
                    lease_id,
                    drive_mode,
                })
                .await?
        }
        JobStart::Prescan => {
            c.scanner
                .start_prescan(pb::StartPrescanRequest { lease_id })
                .await?
        }
    };
    out.message(job.get_ref(), human::job)
}

/// Reads and parses a fit file (`-`: standard input).
fn read_fit_file(path: &Path) -> Result<fit_file::FitFile, CtlError> {
    let text = if path == Path::new("-") {
        let mut text = String::new();
        std::io::stdin()
            .read_to_string(&mut text)
            .map_err(|e| CtlError::io("standard input", e))?;
        text
    } else {
        std::fs::read_to_string(path).map_err(|e| CtlError::io(path, e))?
    };
    fit_file::parse(&text).map_err(|message| CtlError::Data {
        path: path.to_path_buf(),
        message,
    })
}

/// `frames get ID [--gsf DIR] [--png FILE]`.
/// Frames asked for in one ListFrames page: the daemon's maximum (a daemon with a
/// smaller one gives fewer, and the pages go on).
const FRAMES_PAGE: u32 = 1000;

/// The newest `limit` stored frames that `filter` keeps (0: every one), fetched page
/// by page, as one answer: every page's frames, newest first, and the token of the
/// page after the last one fetched (empty when no older frame is left).
async fn list_frames(
    c: &mut Clients,
    limit: u32,
    filter: &pb::ListFramesRequest,
) -> Result<pb::ListFramesResponse, CtlError> {
    let mut list = pb::ListFramesResponse::default();
    loop {
        let left = match limit {
            0 => FRAMES_PAGE,
            n => (n as usize - list.frames.len()).min(FRAMES_PAGE as usize) as u32,
        };
        let page = c
            .scanner
            .list_frames(pb::ListFramesRequest {
                page_size: left as i32,
                page_token: list.next_page_token.clone(),
                ..filter.clone()
            })
            .await?
            .into_inner();
        // A token that does not move on would never end the listing.
        let stuck = page.next_page_token == list.next_page_token;
        list.frames.extend(page.frames);
        list.next_page_token = page.next_page_token;
        if limit > 0 && list.frames.len() >= limit as usize {
            list.frames.truncate(limit as usize);
            return Ok(list);
        }
        if list.next_page_token.is_empty() || stuck {
            return Ok(list);
        }
    }
}

async fn frames_get(c: &mut Clients, args: &FramesGet, out: &Out) -> Result<(), CtlError> {
    let include_pixels = args.gsf.is_some() || args.png.is_some();
    let mut frame = c
        .scanner
        .get_frame(pb::GetFrameRequest {
            id: args.id.clone(),
            include_pixels,
        })
        .await?
        .into_inner();
    let mut written = Vec::new();
    if include_pixels {
        let n = frame.pixels as usize * frame.lines as usize;
        if frame.trace_um.len() != n || frame.retrace_um.len() != n {
            return Err(CtlError::from(tonic::Status::data_loss(format!(
                "frame {} is {} × {} pixels but the daemon sent {} trace and {} retrace heights",
                frame.id,
                frame.pixels,
                frame.lines,
                frame.trace_um.len(),
                frame.retrace_um.len()
            ))));
        }
    }
    if let Some(dir) = &args.gsf {
        written.extend(write_gsf_files(dir, &frame)?);
    }
    if let Some(path) = &args.png {
        let settings = frame.settings.unwrap_or_default();
        let range_um = settings.range_um.unwrap_or(0.0);
        let x_edge_um = settings.offset_um.unwrap_or(0.0) - range_um / 2.0;
        let y_edge_um = settings.y_offset_um.unwrap_or(0.0) - range_um / 2.0;
        let (name, heights) = match args.channel {
            ChannelArg::Trace => ("trace", &frame.trace_um),
            ChannelArg::Retrace => ("retrace", &frame.retrace_um),
        };
        let channel = FrameChannel {
            frame_id: &frame.id,
            channel: name,
            pixels: frame.pixels as usize,
            lines: frame.lines as usize,
            range_um,
            x_min_um: x_edge_um,
            y_min_um: y_edge_um,
            heights_um: heights,
        };
        let colormap = match args.colormap {
            ColormapArg::Viridis => Colormap::Viridis,
            ColormapArg::Gold => Colormap::Gold,
            ColormapArg::Gray => Colormap::Gray,
        };
        // Drawn into a temporary file beside it, then renamed: no half-drawn picture
        // is left under the name asked for. Creating it first gives the operating
        // system's word when the place cannot be written.
        let file_name = path.file_name().unwrap_or_default().to_string_lossy();
        let temp = path.with_file_name(format!(".{file_name}.tmp.png"));
        std::fs::File::create(&temp).map_err(|e| CtlError::io(path, e))?;
        let drawn = frame_png::write_png(&temp, &channel, colormap, args.level)
            .map_err(|e| CtlError::Io {
                path: path.clone(),
                message: e.message,
            })
            .and_then(|_| std::fs::rename(&temp, path).map_err(|e| CtlError::io(path, e)));
        if drawn.is_err() {
            let _ = std::fs::remove_file(&temp);
        }
        drawn?;
        written.push(path.display().to_string());
    }
    // The pixels went to files; stdout keeps the metadata.
    frame.trace_um.clear();
    frame.retrace_um.clear();
    out.message(&frame, human::frame)?;
    if !out.json {
        for file in written {
            out.text(&format!("wrote {file}"))?;
        }
    }
    Ok(())
}

/// Writes `<id>-trace.gsf` and `<id>-retrace.gsf` into `dir` (created if missing),
/// each through a temporary file renamed into place; returns the paths written.
fn write_gsf_files(dir: &Path, frame: &pb::Frame) -> Result<Vec<String>, CtlError> {
    std::fs::create_dir_all(dir).map_err(|e| CtlError::io(dir, e))?;
    let settings = frame.settings.unwrap_or_default();
    let range_um = settings.range_um.unwrap_or(0.0);
    // The top-left corner: row 0 is line 0, the smallest y (as the daemon's files).
    let x_edge_m = (settings.offset_um.unwrap_or(0.0) - range_um / 2.0) * 1e-6;
    let y_edge_m = (settings.y_offset_um.unwrap_or(0.0) - range_um / 2.0) * 1e-6;
    // The mode as the daemon's own files name it (`open_loop`).
    let mode = human::drive_mode_name(frame.drive_mode).to_lowercase();
    let mut extra = vec![
        ("FrameId".to_owned(), frame.id.clone()),
        (
            "LineRateHz".to_owned(),
            frame.served_line_rate_hz.to_string(),
        ),
        ("DriveMode".to_owned(), mode.clone()),
    ];
    if let Some(fit) = &frame.fit {
        extra.push(("FitOrder".to_owned(), fit.order.to_string()));
    }
    let mut written = Vec::new();
    for (name, heights_um) in [("trace", &frame.trace_um), ("retrace", &frame.retrace_um)] {
        let title = format!("Topography ({name}, {mode})");
        let data_m: Vec<f64> = heights_um.iter().map(|h| h * 1e-6).collect();
        let image = GsfImage {
            x_res: frame.pixels as usize,
            y_res: frame.lines as usize,
            x_real_m: range_um * 1e-6,
            y_real_m: range_um * 1e-6,
            x_offset_m: x_edge_m,
            y_offset_m: y_edge_m,
            z_units: "m",
            title: &title,
            extra: &extra,
            data_m: &data_m,
        };
        let path = dir.join(format!("{}-{name}.gsf", frame.id));
        let bytes = gsf::encode(&image).map_err(|e| CtlError::io(&path, e))?;
        let temp = dir.join(format!(".{}-{name}.gsf.tmp", frame.id));
        std::fs::write(&temp, &bytes).map_err(|e| CtlError::io(&temp, e))?;
        std::fs::rename(&temp, &path).map_err(|e| CtlError::io(&path, e))?;
        written.push(path.display().to_string());
    }
    Ok(written)
}
