//! The frame writer: one named thread (`postfit-writer`) that does every write of
//! the daemon's data directory — the last good fit (`fit.json`) and the frames — so
//! that the device thread never opens, writes or syncs a file.
//!
//! The device hands work over without ever waiting:
//!
//! - [`FrameWriter::save_fit`] puts the fit in a one-place slot and wakes the
//!   writer; a fit that arrives before the previous one was written replaces it
//!   (latest wins: only the last good fit matters after a restart).
//! - [`FrameWriter::save_frame`] sends the frame's metadata and a closure that
//!   builds its files (µm → m, GSF and JSON encoding run on the writer, not on the
//!   device thread) through a bounded channel, and returns a [`PendingFrame`] the
//!   device polls between blocks. The writer saves the frame crash-safely
//!   ([`FrameStore::save`]: temporary directory, every file synced, rename, directory
//!   synced), adds it to the [`FrameIndex`], and only then reports it durable.
//!
//! - [`FrameWriter::save_prescan`] sends a prescan's record through the same channel;
//!   the writer saves it in `data_dir/prescans/` and drops the oldest beyond the bound
//!   ([`FrameStore::save_prescan`]). A failure is logged as an error naming the file:
//!   the prescan and its fit are in force regardless, only a restart forgets it.
//!
//! Work is done in order: a fit handed over before a frame is on disk before it. When
//! every [`FrameWriter`] is dropped (the device thread ended) the writer saves the
//! fit still pending, if any, and ends; [`WriterThread::join`] waits for that.

use std::num::NonZeroUsize;
use std::path::PathBuf;
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;

use super::gsf::GsfImage;
use super::index::FrameIndex;
use super::store::{FrameFiles, FrameStore, StoreError};
use crate::records::FrameMeta;

/// Messages the channel holds at most. One frame is in flight at a time (its job
/// does not end before it is durable) and fit wakes do not pile up (one per slot
/// fill), so this is never reached in practice; if it were, the frame would fail
/// with [`SaveError::Busy`] rather than block the device.
const QUEUE: usize = 8;

/// One image channel of a frame, owned, as the build closure of a frame makes it.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelImage {
    /// The file stem: `<id>-<name>.gsf`.
    pub name: String,
    /// GSF `Title`.
    pub title: String,
    /// Further GSF header fields.
    pub extra: Vec<(String, String)>,
    /// Pixels per row.
    pub x_res: usize,
    /// Rows.
    pub y_res: usize,
    /// Width, m.
    pub x_real_m: f64,
    /// Height, m.
    pub y_real_m: f64,
    /// x of the first column, m.
    pub x_offset_m: f64,
    /// y of the first row, m.
    pub y_offset_m: f64,
    /// Unit of the values, e.g. `m`.
    pub z_units: String,
    /// The values, row-major, in `z_units`.
    pub data_m: Vec<f64>,
}

impl ChannelImage {
    /// The channel as the GSF writer takes it.
    pub fn gsf(&self) -> GsfImage<'_> {
        GsfImage {
            x_res: self.x_res,
            y_res: self.y_res,
            x_real_m: self.x_real_m,
            y_real_m: self.y_real_m,
            x_offset_m: self.x_offset_m,
            y_offset_m: self.y_offset_m,
            z_units: &self.z_units,
            title: &self.title,
            extra: &self.extra,
            data_m: &self.data_m,
        }
    }
}

/// A frame's files besides its metadata, as its build closure makes them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameContent {
    /// One GSF file each.
    pub channels: Vec<ChannelImage>,
    /// Further JSON documents, e.g. `("truth", value)` → `<id>-truth.json`.
    pub extra_json: Vec<(String, Value)>,
}

/// Builds a frame's files on the writer thread from its metadata; an `Err` is the
/// reason the frame cannot be saved.
pub type BuildFrame = Box<dyn FnOnce(&FrameMeta) -> Result<FrameContent, String> + Send>;

/// Why a frame was not saved.
#[derive(Debug, thiserror::Error)]
pub enum SaveError {
    /// The store refused or failed (it names the path and the reason).
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The frame's files could not be built.
    #[error("cannot encode the frame: {0}")]
    Build(String),
    /// The writer's queue is full (a bug: one frame is saved at a time).
    #[error("the frame writer is busy with earlier frames; try again")]
    Busy,
    /// The writer thread is gone.
    #[error("the frame writer is not running (see the log); restart postfitd")]
    WriterGone,
}

/// What the writer says of a frame it was given: the paths of its files in their
/// final place, once durable.
pub type SaveOutcome = Result<Vec<PathBuf>, SaveError>;

/// What the writer thread is asked to do.
enum Message {
    /// The fit slot was filled.
    Fit,
    /// Save a frame (boxed: the metadata is large beside a wake).
    Frame(Box<FrameRequest>),
    /// Save a prescan: its id, its record, how many to keep.
    Prescan(Box<(String, Value, NonZeroUsize)>),
}

/// A frame to save.
struct FrameRequest {
    /// Its metadata: `<id>.json`, and what the index gets.
    meta: FrameMeta,
    /// Builds its other files.
    build: BuildFrame,
    /// Where the outcome goes (room for one: the writer never blocks on it).
    done: SyncSender<SaveOutcome>,
}

/// The device's side of the writer: hand work over, never wait. Cloneable.
#[derive(Clone)]
pub struct FrameWriter {
    /// To the writer thread (bounded; only ever `try_send`).
    tx: SyncSender<Message>,
    /// The fit to save next, if any (latest wins).
    fit: Arc<Mutex<Option<Value>>>,
    /// The store written to.
    store: Arc<FrameStore>,
    /// The index the writer updates.
    index: Arc<FrameIndex>,
}

impl std::fmt::Debug for FrameWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameWriter")
            .field("data_dir", &self.store.data_dir())
            .field("frames", &self.index.len())
            .finish_non_exhaustive()
    }
}

impl FrameWriter {
    /// The store written to (for reading by handlers).
    pub fn store(&self) -> &Arc<FrameStore> {
        &self.store
    }

    /// The index of stored frames.
    pub fn index(&self) -> &Arc<FrameIndex> {
        &self.index
    }

    /// A fresh frame id (in memory: no file is touched).
    pub fn next_id(&self) -> String {
        self.store.next_id()
    }

    /// Has `fit` saved as `fit.json`, the last good fit, soon; never blocks (the
    /// slot's lock is only held to swap a value). A fit not yet written is replaced.
    /// Failures are logged by the writer as errors naming the file.
    pub fn save_fit(&self, fit: Value) {
        let was_pending = self
            .fit
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .replace(fit)
            .is_some();
        if !was_pending {
            // A wake already queued finds the new value; a full queue will too.
            match self.tx.try_send(Message::Fit) {
                Ok(()) | Err(TrySendError::Full(_)) => {}
                Err(TrySendError::Disconnected(_)) => tracing::error!(
                    "could not save the fit as the last good fit: the frame writer is not running"
                ),
            }
        }
    }

    /// Has prescan `id` (its record `value`) saved in `data_dir/prescans/` soon,
    /// dropping the oldest beyond the newest `keep`; never blocks. Failures (and a
    /// full queue, which one job at a time never fills) are logged as errors.
    pub fn save_prescan(&self, id: &str, value: Value, keep: NonZeroUsize) {
        let message = Message::Prescan(Box::new((id.to_owned(), value, keep)));
        match self.tx.try_send(message) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => tracing::error!(
                prescan_id = %id,
                "could not save the prescan: the frame writer is busy; it is in force but a restart forgets it"
            ),
            Err(TrySendError::Disconnected(_)) => tracing::error!(
                prescan_id = %id,
                "could not save the prescan: the frame writer is not running"
            ),
        }
    }

    /// Hands frame `meta` over for saving, its other files to be made by `build`;
    /// never blocks. Poll the returned [`PendingFrame`] for the outcome.
    ///
    /// # Errors
    /// [`SaveError::Busy`] if the queue is full, [`SaveError::WriterGone`] if the
    /// writer thread is gone; nothing is written then.
    pub fn save_frame(
        &self,
        meta: FrameMeta,
        build: BuildFrame,
    ) -> Result<PendingFrame, SaveError> {
        let (done, rx) = mpsc::sync_channel(1);
        let request = Box::new(FrameRequest { meta, build, done });
        match self.tx.try_send(Message::Frame(request)) {
            Ok(()) => Ok(PendingFrame { rx }),
            Err(TrySendError::Full(_)) => Err(SaveError::Busy),
            Err(TrySendError::Disconnected(_)) => Err(SaveError::WriterGone),
        }
    }
}

/// A frame handed to the writer, not yet reported on.
#[derive(Debug)]
pub struct PendingFrame {
    /// The writer's answer.
    rx: Receiver<SaveOutcome>,
}

impl PendingFrame {
    /// The outcome, if the writer has finished with the frame; never blocks.
    pub fn try_outcome(&self) -> Option<SaveOutcome> {
        match self.rx.try_recv() {
            Ok(outcome) => Some(outcome),
            Err(TryRecvError::Empty) => None,
            Err(TryRecvError::Disconnected) => Some(Err(SaveError::WriterGone)),
        }
    }

    /// The outcome, waiting at most `timeout` for it.
    pub fn wait(&self, timeout: Duration) -> Option<SaveOutcome> {
        match self.rx.recv_timeout(timeout) {
            Ok(outcome) => Some(outcome),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => Some(Err(SaveError::WriterGone)),
        }
    }
}

/// The running writer thread.
#[derive(Debug)]
pub struct WriterThread {
    /// The OS thread.
    join: std::thread::JoinHandle<()>,
}

impl WriterThread {
    /// Waits for the writer to end: it ends once every [`FrameWriter`] is dropped,
    /// after saving the fit still pending.
    ///
    /// # Errors
    /// When the thread panicked outside a frame (a frame's panic fails that frame).
    pub fn join(self) -> Result<(), String> {
        self.join
            .join()
            .map_err(|_| "the frame writer thread panicked".to_string())
    }
}

/// Starts the writer thread on `store`, adding each durable frame to `index`.
///
/// # Errors
/// When the OS cannot start the thread.
pub fn spawn(
    store: Arc<FrameStore>,
    index: Arc<FrameIndex>,
) -> std::io::Result<(FrameWriter, WriterThread)> {
    let (tx, rx) = mpsc::sync_channel(QUEUE);
    let fit = Arc::new(Mutex::new(None));
    let writer = Writer {
        rx,
        fit: fit.clone(),
        store: store.clone(),
        index: index.clone(),
    };
    let join = std::thread::Builder::new()
        .name("postfit-writer".into())
        .spawn(move || writer.run())?;
    Ok((
        FrameWriter {
            tx,
            fit,
            store,
            index,
        },
        WriterThread { join },
    ))
}

/// The writer thread's state.
struct Writer {
    /// Work.
    rx: Receiver<Message>,
    /// The fit to save next.
    fit: Arc<Mutex<Option<Value>>>,
    /// Where to write.
    store: Arc<FrameStore>,
    /// Where durable frames go.
    index: Arc<FrameIndex>,
}

impl Writer {
    /// Serves messages until every sender is gone; saves a pending fit before each
    /// message and once more at the end.
    fn run(self) {
        loop {
            let message = self.rx.recv();
            self.flush_fit();
            match message {
                Ok(Message::Fit) => {}
                Ok(Message::Frame(request)) => self.frame(request),
                Ok(Message::Prescan(prescan)) => self.prescan(*prescan),
                Err(_) => break,
            }
        }
        tracing::debug!("frame writer stopped");
    }

    /// Saves the pending fit, if any, logging a failure as an error.
    fn flush_fit(&self) {
        let Some(fit) = self.fit.lock().unwrap_or_else(|e| e.into_inner()).take() else {
            return;
        };
        let started = Instant::now();
        match self.store.save_state("fit", &fit) {
            Ok(()) => tracing::info!(
                prescan_id = fit["prescan_id"].as_str().unwrap_or(""),
                save_s = started.elapsed().as_secs_f64(),
                "saved the last good fit"
            ),
            Err(e) => tracing::error!(error = %e, "could not save the fit as the last good fit"),
        }
    }

    /// Saves one prescan, logging a failure as an error.
    fn prescan(&self, (id, value, keep): (String, Value, NonZeroUsize)) {
        let started = Instant::now();
        match self.store.save_prescan(&id, &value, keep) {
            Ok(removed) => tracing::debug!(
                prescan_id = %id,
                dropped = removed.len(),
                save_s = started.elapsed().as_secs_f64(),
                "saved the prescan"
            ),
            Err(e) => tracing::error!(
                prescan_id = %id,
                error = %e,
                "could not save the prescan: it is in force but a restart forgets it"
            ),
        }
    }

    /// Saves one frame and reports the outcome; a panic while building or saving
    /// fails that frame, not the writer.
    fn frame(&self, request: Box<FrameRequest>) {
        let FrameRequest { meta, build, done } = *request;
        let id = meta.id.clone();
        let started = Instant::now();
        let outcome =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.save(meta, build)))
                .unwrap_or_else(|_| Err(SaveError::Build("the encoder panicked (a bug)".into())));
        match &outcome {
            Ok(_) => {
                tracing::debug!(frame = %id, save_s = started.elapsed().as_secs_f64(), "frame durable")
            }
            Err(e) => tracing::debug!(frame = %id, error = %e, "frame not saved"),
        }
        // Room for one, and the device may have gone: never blocks.
        let _ = done.try_send(outcome);
    }

    /// Builds, saves and indexes one frame.
    fn save(&self, meta: FrameMeta, build: BuildFrame) -> SaveOutcome {
        let meta_json = serde_json::to_value(&meta)
            .map_err(|e| SaveError::Build(format!("frame metadata: {e}")))?;
        let content = build(&meta).map_err(SaveError::Build)?;
        let channels: Vec<GsfImage<'_>> = content.channels.iter().map(ChannelImage::gsf).collect();
        let names: Vec<&str> = content.channels.iter().map(|c| c.name.as_str()).collect();
        let extra_json: Vec<(&str, &Value)> = content
            .extra_json
            .iter()
            .map(|(name, value)| (name.as_str(), value))
            .collect();
        let files = FrameFiles {
            id: &meta.id,
            meta: &meta_json,
            channels: &channels,
            channel_names: &names,
            extra_json: &extra_json,
        };
        let paths = self.store.save(&files)?;
        self.index.insert(Arc::new(meta));
        Ok(paths)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::durability::{Durability, OsDurability};
    use std::path::Path;
    use std::sync::Condvar;

    /// Holds the first sync of a state file (`.tmp-fit…`) until opened; counts them.
    #[derive(Debug, Default)]
    struct HoldFirstFit {
        /// (fit syncs begun, open).
        state: Mutex<(u32, bool)>,
        changed: Condvar,
    }

    impl Durability for HoldFirstFit {
        fn sync_file(&self, file: &std::fs::File, path: &Path) -> std::io::Result<()> {
            let is_fit = path
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(".tmp-fit.json"));
            if is_fit {
                let mut state = self.state.lock().unwrap();
                state.0 += 1;
                self.changed.notify_all();
                let (state, _) = self
                    .changed
                    .wait_timeout_while(state, Duration::from_secs(60), |(_, open)| !*open)
                    .unwrap();
                drop(state);
            }
            OsDurability.sync_file(file, path)
        }

        fn sync_dir(&self, dir: &Path) -> std::io::Result<()> {
            OsDurability.sync_dir(dir)
        }
    }

    #[test]
    fn fits_handed_over_while_one_is_written_coalesce_to_the_latest() {
        let dir = tempfile::tempdir().unwrap();
        let hold = Arc::new(HoldFirstFit::default());
        let store = Arc::new(FrameStore::open_with(dir.path(), hold.clone()).unwrap());
        let (writer, thread) = spawn(store.clone(), Arc::new(FrameIndex::new())).unwrap();
        writer.save_fit(serde_json::json!({ "n": 1 }));
        {
            let state = hold.state.lock().unwrap();
            let (state, _) = hold
                .changed
                .wait_timeout_while(state, Duration::from_secs(60), |(begun, _)| *begun == 0)
                .unwrap();
            assert_eq!(state.0, 1, "the first fit is being synced");
        }
        // Handed over without blocking while the writer is stuck on the first.
        for n in 2..=5 {
            writer.save_fit(serde_json::json!({ "n": n }));
        }
        hold.state.lock().unwrap().1 = true;
        hold.changed.notify_all();
        drop(writer);
        thread.join().unwrap();
        assert_eq!(
            store.load_state("fit").unwrap(),
            Some(serde_json::json!({ "n": 5 }))
        );
        assert_eq!(
            hold.state.lock().unwrap().0,
            2,
            "fits 2 to 4 were never written"
        );
    }
}
