//! The real daemon ([`postfit::daemon::run`]) started in-process for one scenario (of
//! the load benchmark, or with any settings, [`BenchDaemon::start_with`], for one cell
//! of `envelope`): loopback on a free port, metrics on another (when the settings serve
//! them), a fresh temporary data directory
//! (`tempfile`, removed when the daemon is dropped), and its own tokio runtime on its
//! own thread, as `postfitd` has one. Also the scrape of its Prometheus endpoint and
//! the reading of one series from it (`prometheus-parse`).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail, ensure};
use prometheus_parse::{Scrape, Value};
use tokio_util::sync::CancellationToken;
use tonic::transport::Channel;

use postfit::config::Settings;
use postfit::device::ClockKind;

use super::client::connect;
use super::{CONNECT_TIMEOUT, FrameSize, LoadConfig, clock_name};

/// Longest a daemon may take to start or to stop.
const DAEMON_TIMEOUT: Duration = Duration::from_secs(60);

/// What the daemon's thread ends with: `Err` says why it stopped or never started.
type DaemonThread = std::thread::JoinHandle<Result<(), String>>;

/// The real daemon on its own runtime and thread.
pub struct BenchDaemon {
    /// Where it serves gRPC.
    pub addr: SocketAddr,
    /// Where it serves `/metrics`.
    metrics_addr: Option<SocketAddr>,
    /// Its pacing block, ms.
    pub block_ms: f64,
    /// Cancelled to stop it.
    shutdown: CancellationToken,
    /// Its thread, until joined.
    thread: Option<DaemonThread>,
    /// Its data directory, removed when the daemon is dropped (after its thread was
    /// asked to stop; on an error path the removal may race the daemon's last write,
    /// which then fails on its own).
    dir: tempfile::TempDir,
}

impl BenchDaemon {
    /// Starts a daemon on `clock` with `frame` as its scan settings and waits
    /// (bounded) until it serves.
    ///
    /// # Errors
    /// No temporary directory, settings the daemon refuses, or a daemon that stops
    /// or does not serve within a minute.
    pub async fn start(config: &LoadConfig, clock: ClockKind, frame: FrameSize) -> Result<Self> {
        Self::start_with(&format!("postfit-load-{}-", clock_name(clock)), |dir| {
            Ok(Settings::validate(config.raw(clock, frame, dir))?)
        })
        .await
    }

    /// Starts a daemon with the settings `settings` makes for its fresh data
    /// directory (a temporary directory named after `prefix`) and waits (bounded)
    /// until it serves.
    ///
    /// # Errors
    /// As [`Self::start`].
    pub async fn start_with(
        prefix: &str,
        settings: impl FnOnce(PathBuf) -> Result<Settings>,
    ) -> Result<Self> {
        let dir = tempfile::Builder::new()
            .prefix(prefix)
            .tempdir()
            .context("creating the daemon's data directory")?;
        let settings = settings(dir.path().to_path_buf())?;
        let block_ms = settings.raw.device.block_ms;
        let shutdown = CancellationToken::new();
        let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
        let thread = spawn_daemon(settings, shutdown.clone(), ready_tx)?;
        let mut daemon = Self {
            addr: SocketAddr::from(([127, 0, 0, 1], 0)),
            metrics_addr: None,
            block_ms,
            shutdown,
            thread: Some(thread),
            dir,
        };
        match tokio::time::timeout(DAEMON_TIMEOUT, ready_rx).await {
            Ok(Ok((addr, metrics_addr))) => {
                daemon.addr = addr;
                daemon.metrics_addr = metrics_addr;
                Ok(daemon)
            }
            Ok(Err(_)) => {
                // It stopped before it was ready: say why.
                let why = daemon.join().await.err().unwrap_or_default();
                bail!("the daemon did not start: {why}")
            }
            Err(_) => bail!("the daemon did not start within {DAEMON_TIMEOUT:?}"),
        }
    }

    /// Stops the daemon and waits (bounded) for its thread.
    ///
    /// # Errors
    /// The daemon ended with an error, its thread panicked, or it did not stop
    /// within a minute.
    pub async fn stop(mut self) -> Result<()> {
        self.shutdown.cancel();
        self.join().await.map_err(|e| anyhow!("the daemon: {e}"))
    }

    /// Waits (bounded) for the daemon's thread; `Err` says why it failed.
    async fn join(&mut self) -> Result<(), String> {
        let Some(thread) = self.thread.take() else {
            return Ok(());
        };
        let joined = tokio::time::timeout(
            DAEMON_TIMEOUT,
            tokio::task::spawn_blocking(|| thread.join()),
        )
        .await;
        match joined {
            Ok(Ok(Ok(result))) => result,
            Ok(Ok(Err(_))) => Err("its thread panicked".into()),
            Ok(Err(e)) => Err(e.to_string()),
            Err(_) => Err(format!("it did not stop within {DAEMON_TIMEOUT:?}")),
        }
    }

    /// Its data directory (the frames' files are under `frames/`).
    pub fn data_dir(&self) -> &Path {
        self.dir.path()
    }

    /// A new connection to the daemon.
    ///
    /// # Errors
    /// It refused or did not answer in time.
    pub async fn channel(&self) -> Result<Channel> {
        connect(self.addr, None).await
    }

    /// Scrapes `GET /metrics` and parses the exposition (bounded).
    ///
    /// # Errors
    /// No metrics served, no answer in time, an answer other than 200, or an
    /// exposition that does not parse.
    pub async fn metrics(&self) -> Result<Scrape> {
        let addr = self.metrics_addr.context("the daemon serves no metrics")?;
        let response = tokio::time::timeout(CONNECT_TIMEOUT, http_get(addr, "/metrics"))
            .await
            .context("scraping the metrics timed out")??;
        let body = http_body(&response)?;
        Scrape::parse(body.lines().map(|l| Ok(l.to_owned())))
            .context("parsing the daemon's metrics")
    }
}

impl Drop for BenchDaemon {
    fn drop(&mut self) {
        // On an error path: the daemon stops; its thread is left to end on its own.
        self.shutdown.cancel();
    }
}

/// Runs the daemon on a runtime of its own on a new thread; `ready` hears its gRPC
/// and metrics addresses once it serves.
fn spawn_daemon(
    settings: Settings,
    shutdown: CancellationToken,
    ready: tokio::sync::oneshot::Sender<(SocketAddr, Option<SocketAddr>)>,
) -> Result<DaemonThread> {
    std::thread::Builder::new()
        .name("postfitd".into())
        .spawn(move || -> Result<(), String> {
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .thread_name("postfitd-worker")
                .build()
                .map_err(|e| format!("the daemon's runtime: {e}"))?;
            runtime.block_on(async move {
                let listener = tokio::net::TcpListener::bind(settings.listen)
                    .await
                    .map_err(|e| format!("binding {}: {e}", settings.listen))?;
                let addr = listener.local_addr().map_err(|e| e.to_string())?;
                postfit::daemon::run(settings, listener, shutdown, move |serving| {
                    let _ = ready.send((addr, serving.metrics_addr));
                })
                .await
                .map(|_| ())
                .map_err(|e| e.to_string())
            })
        })
        .context("starting the daemon's thread")
}

/// One HTTP/1.0 `GET` (so the answer is neither chunked nor kept alive): the raw
/// response, read to the server's close.
async fn http_get(addr: SocketAddr, path: &str) -> Result<String> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut socket = tokio::net::TcpStream::connect(addr)
        .await
        .with_context(|| format!("connecting to {addr}"))?;
    let request = format!("GET {path} HTTP/1.0\r\nHost: {addr}\r\n\r\n");
    socket.write_all(request.as_bytes()).await?;
    let mut response = Vec::new();
    socket.read_to_end(&mut response).await?;
    String::from_utf8(response).context("the metrics are not UTF-8")
}

/// The body of a raw HTTP response, when its status is 200.
fn http_body(response: &str) -> Result<&str> {
    let (head, body) = response
        .split_once("\r\n\r\n")
        .context("the metrics answer has no end of headers")?;
    let status = head.lines().next().unwrap_or_default();
    ensure!(
        status.split_whitespace().nth(1) == Some("200"),
        "the metrics answer is not 200 OK: {status}"
    );
    Ok(body)
}

/// The value of the one sample of `name` whose labels include every pair of
/// `labels`, as a count (0 when there is none: a family the daemon has not yet
/// written a sample of).
///
/// # Errors
/// More than one sample matches, or it is a histogram or a summary.
pub fn metric(scrape: &Scrape, name: &str, labels: &[(&str, &str)]) -> Result<u64> {
    let mut found = scrape
        .samples
        .iter()
        .filter(|s| s.metric == name && labels.iter().all(|(k, v)| s.labels.get(k) == Some(*v)));
    let Some(sample) = found.next() else {
        return Ok(0);
    };
    ensure!(
        found.next().is_none(),
        "the metrics have more than one sample of {name}{labels:?}"
    );
    match sample.value {
        Value::Counter(v) | Value::Gauge(v) | Value::Untyped(v) => Ok(v as u64),
        _ => bail!("{name} is not a counter or a gauge"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An exposition as the daemon writes it (text format 0.0.4).
    const EXPOSITION: &str = "\
# HELP postfit_stream_clients Streams open now.
# TYPE postfit_stream_clients gauge
postfit_stream_clients{stream=\"status\"} 202
postfit_stream_clients{stream=\"telemetry\"} 1
# HELP postfit_stream_lagged_messages Messages dropped for slow readers.
# TYPE postfit_stream_lagged_messages counter
postfit_stream_lagged_messages_total{stream=\"status\"} 12
postfit_stream_lagged_messages_total{stream=\"telemetry\"} 3400
# EOF
";

    fn scrape(text: &str) -> Scrape {
        Scrape::parse(text.lines().map(|l| Ok(l.to_owned()))).unwrap()
    }

    #[test]
    fn metric_reads_one_series_by_its_labels() {
        let s = scrape(EXPOSITION);
        let clients = |stream| metric(&s, "postfit_stream_clients", &[("stream", stream)]);
        assert_eq!(clients("status").unwrap(), 202);
        assert_eq!(clients("telemetry").unwrap(), 1);
        let lagged = |stream| {
            metric(
                &s,
                "postfit_stream_lagged_messages_total",
                &[("stream", stream)],
            )
        };
        assert_eq!(lagged("status").unwrap(), 12);
        assert_eq!(lagged("telemetry").unwrap(), 3400);
        assert_eq!(metric(&s, "postfit_absent", &[]).unwrap(), 0);
        assert_eq!(
            metric(&s, "postfit_stream_clients", &[("stream", "other")]).unwrap(),
            0
        );
    }

    #[test]
    fn an_ambiguous_series_is_an_error() {
        let s = scrape(EXPOSITION);
        let e = metric(&s, "postfit_stream_clients", &[]).unwrap_err();
        assert!(e.to_string().contains("more than one"), "{e}");
    }

    #[test]
    fn the_body_is_taken_only_from_a_200() {
        let ok = "HTTP/1.0 200 OK\r\ncontent-type: text/plain\r\n\r\nx 1\n";
        assert_eq!(http_body(ok).unwrap(), "x 1\n");
        let missing = "HTTP/1.0 404 Not Found\r\n\r\n";
        assert!(http_body(missing).unwrap_err().to_string().contains("404"));
        assert!(http_body("HTTP/1.0 200 OK\r\n").is_err());
    }
}
