//! The frame store: every frame as a directory of files under `data_dir/frames/`, the
//! recent prescans under `data_dir/prescans/`, and small state files (the last good
//! fit) directly in `data_dir/`.
//!
//! ```text
//! data_dir/
//!   fit.json                          state, see FrameStore::save_state
//!   prescans/
//!     000041-prescan-6935f0a1-0003.json   one prescan each, see FrameStore::save_prescan
//!     .tmp-000042-….json              a prescan being written (or left by a crash)
//!   frames/
//!     frame-000001/
//!       frame-000001.json             metadata: settings, fit, prescan id, timings …
//!       frame-000001-trace.gsf        one GSF file per channel
//!       frame-000001-retrace.gsf
//!       frame-000001-truth.json       extras
//!     .tmp-frame-000002/              a frame being written (or left by a crash)
//! ```
//!
//! Crash safety comes from renames, which POSIX makes atomic: a frame is written in
//! full into `frames/.tmp-<id>/`, every file synced, then the directory is renamed to
//! `frames/<id>/` and `frames/` itself synced. A crash therefore leaves either the
//! complete frame or a `.tmp-` directory, which [`FrameStore::open`] removes; no file
//! is ever half written under its final name. State files go the same way through a
//! temporary file in `data_dir/`, prescans through one in `prescans/`.

use std::fs::{self, OpenOptions};
use std::io::{self, Read, Write};
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use serde_json::Value;

use super::durability::{Durability, OsDurability};
use super::gsf::{self, GsfError, GsfImage};

/// Prefix of everything written but not yet renamed into place.
const TMP_PREFIX: &str = ".tmp-";
/// Prefix of a frame id; the number follows, zero-padded to [`ID_DIGITS`].
const ID_PREFIX: &str = "frame-";
/// Digits of the frame number in an id (more once the number outgrows them).
const ID_DIGITS: usize = 6;
/// Longest channel, extra or state name accepted.
const MAX_NAME_LEN: usize = 64;
/// Digits of the sequence number that orders the prescan files.
const PRESCAN_SEQ_DIGITS: usize = 6;

/// Distinguishes the temporary files of concurrent [`FrameStore::save_state`] calls.
static STATE_TMP_SEQ: AtomicU64 = AtomicU64::new(0);

/// One frame to be saved by [`FrameStore::save`], borrowed from the caller.
#[derive(Debug, Clone, Copy)]
pub struct FrameFiles<'a> {
    /// The frame id, from [`FrameStore::next_id`] (`frame-NNNNNN`).
    pub id: &'a str,
    /// The metadata (settings, fit used, prescan id, timings, metrics); `<id>.json`,
    /// and what [`FrameStore::list`] and [`FrameStore::get`] return.
    pub meta: &'a Value,
    /// The image channels, e.g. trace and retrace topography; one GSF file each.
    pub channels: &'a [GsfImage<'a>],
    /// File stems of the channels, one per channel and distinct, e.g.
    /// `["trace", "retrace"]`: `<id>-trace.gsf`, `<id>-retrace.gsf`.
    pub channel_names: &'a [&'a str],
    /// Further JSON documents, e.g. `("truth", value)` → `<id>-truth.json`.
    pub extra_json: &'a [(&'a str, &'a Value)],
}

/// Why the store cannot do what was asked. Every message names the path and says
/// what to do; it includes the underlying error's text so it stands on one line.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// A file-system operation failed.
    #[error("cannot {action} {}: {error}; check storage.data_dir", .path.display())]
    Io {
        /// What was being done, e.g. `write frame frame-000001 to`.
        action: String,
        /// The path it was done to.
        path: PathBuf,
        /// What the operating system said.
        error: io::Error,
    },
    /// The id is not of the form `frame-NNNNNN` (this also refuses path traversal).
    #[error(
        "`{id}` is not a frame id: expected `frame-` and six digits, e.g. frame-000001; take one from next_id()"
    )]
    BadId {
        /// The id given.
        id: String,
    },
    /// A channel, extra or state name would not make a plain file name.
    #[error(
        "{what} name `{name}` is not allowed: use 1 to {MAX_NAME_LEN} ASCII letters, digits, `_` or `-`"
    )]
    BadName {
        /// `channel`, `extra`, `state` or `prescan`.
        what: &'static str,
        /// The name given.
        name: String,
    },
    /// The channels and their names do not pair up.
    #[error(
        "frame {id} has {channels} channels but {names} channel names; give one name per channel"
    )]
    ChannelNames {
        /// The frame id.
        id: String,
        /// Channels given.
        channels: usize,
        /// Names given.
        names: usize,
    },
    /// Two channels, or two extras, share a name.
    #[error("frame {id} has two {what}s named `{name}`; give each a distinct name")]
    Duplicate {
        /// The frame id.
        id: String,
        /// `channel` or `extra`.
        what: &'static str,
        /// The repeated name.
        name: String,
    },
    /// A frame with this id exists already, or is being written right now.
    #[error("frame {id} already exists or is being written ({}); take a fresh id from next_id()", .path.display())]
    Exists {
        /// The frame id.
        id: String,
        /// The directory in the way.
        path: PathBuf,
    },
    /// A channel cannot be encoded as GSF; nothing was written.
    #[error("cannot save channel `{channel}` of frame {id}: {error}")]
    Encode {
        /// The frame id.
        id: String,
        /// The channel name.
        channel: String,
        /// What is wrong with the image.
        error: GsfError,
    },
    /// A stored GSF file cannot be read back.
    #[error("{} is not a readable GSF file: {error}; move the frame directory out of storage.data_dir", .path.display())]
    BadGsf {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        error: GsfError,
    },
    /// A file a frame's other files name is not there.
    #[error("{} is missing: the frame is incomplete; move the frame directory out of storage.data_dir", .path.display())]
    Missing {
        /// The file.
        path: PathBuf,
    },
    /// A stored file's name holds something that is not a regular file: a symbolic
    /// link, a directory, a FIFO. The store writes only regular files, and reads only
    /// them, so a link planted in a frame's directory cannot serve another file.
    #[error("{} is {what}, not a regular file the store wrote; move the frame directory out of storage.data_dir", .path.display())]
    NotAFile {
        /// The path.
        path: PathBuf,
        /// What it is instead: `a symbolic link`, `a directory`, ….
        what: &'static str,
    },
    /// A stored file was replaced or shortened after it was checked, while an answer
    /// was streaming it.
    #[error("{} changed while it was being read (replaced or shortened); read it again", .path.display())]
    Changed {
        /// The file.
        path: PathBuf,
    },
    /// A stored JSON file (frame metadata, extra or state) is corrupt.
    #[error("{} is not valid JSON ({error}); move it away or delete it, then retry", .path.display())]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// Where parsing failed.
        error: serde_json::Error,
    },
}

/// Frames and state on disk under one data directory. Shareable between threads:
/// every method takes `&self`. Every method but [`FrameStore::next_id`] does file
/// I/O and may block: the daemon calls them from its writer thread or from
/// `spawn_blocking`, never from the device thread or a tokio worker.
#[derive(Debug)]
pub struct FrameStore {
    /// How writes are synced.
    durability: Arc<dyn Durability>,
    /// The data directory, for state files.
    data_dir: PathBuf,
    /// `data_dir/frames`, one directory per frame.
    frames_dir: PathBuf,
    /// `data_dir/prescans`, one file per prescan.
    prescans_dir: PathBuf,
    /// Sequence number of the next prescan file: above every one on disk.
    next_prescan_seq: AtomicU64,
    /// Number of the next id [`FrameStore::next_id`] hands out; above every frame on
    /// disk so a number is never reused, atomic so threads never get the same one.
    next_number: AtomicU64,
}

impl FrameStore {
    /// Opens the store in `data_dir`, creating `data_dir/frames/` and
    /// `data_dir/prescans/` if needed.
    ///
    /// Removes what a crash left behind (`.tmp-*` directories in `frames/`, `.tmp-*`
    /// files in `prescans/` and state files in `data_dir/`), with a warning naming
    /// them, and continues the frame numbering after the highest frame on disk.
    ///
    /// # Errors
    ///
    /// [`StoreError::Io`] if the directory cannot be created or listed, or a leftover
    /// cannot be removed.
    pub fn open(data_dir: &Path) -> Result<FrameStore, StoreError> {
        Self::open_with(data_dir, Arc::new(OsDurability))
    }

    /// [`FrameStore::open`], syncing through `durability` (a slowed or gated sync in
    /// tests and benchmarks; [`OsDurability`] is what `open` uses).
    ///
    /// # Errors
    ///
    /// As [`FrameStore::open`].
    pub fn open_with(
        data_dir: &Path,
        durability: Arc<dyn Durability>,
    ) -> Result<FrameStore, StoreError> {
        let frames_dir = data_dir.join("frames");
        fs::create_dir_all(&frames_dir)
            .map_err(|e| io_error("create the frames directory", &frames_dir, e))?;

        let mut highest = 0;
        let mut removed = Vec::new();
        for (name, path, is_dir) in entries(&frames_dir)? {
            if name.starts_with(TMP_PREFIX) {
                remove_leftover(&path, is_dir)?;
                removed.push(path);
            } else if let Some(number) = parse_id(&name).filter(|_| is_dir) {
                highest = highest.max(number);
            }
        }
        let prescans_dir = data_dir.join("prescans");
        fs::create_dir_all(&prescans_dir)
            .map_err(|e| io_error("create the prescans directory", &prescans_dir, e))?;
        let mut highest_prescan = 0;
        for (name, path, is_dir) in entries(&prescans_dir)? {
            if name.starts_with(TMP_PREFIX) && !is_dir {
                remove_leftover(&path, false)?;
                removed.push(path);
            } else if let Some(seq) = parse_prescan_file(&name).filter(|_| !is_dir) {
                highest_prescan = highest_prescan.max(seq);
            }
        }
        for (name, path, is_dir) in entries(data_dir)? {
            if name.starts_with(TMP_PREFIX) && !is_dir {
                remove_leftover(&path, false)?;
                removed.push(path);
            }
        }
        if !removed.is_empty() {
            let names: Vec<String> = removed.iter().map(|p| p.display().to_string()).collect();
            tracing::warn!(
                count = removed.len(),
                removed = ?names,
                "removed files left by an interrupted write (a crash or kill); \
                 the frames they belonged to were never completed"
            );
        }
        Ok(FrameStore {
            durability,
            data_dir: data_dir.to_owned(),
            frames_dir,
            prescans_dir,
            next_prescan_seq: AtomicU64::new(highest_prescan + 1),
            next_number: AtomicU64::new(highest + 1),
        })
    }

    /// The directory holding one directory per frame (`data_dir/frames`).
    pub fn frames_dir(&self) -> &Path {
        &self.frames_dir
    }

    /// The data directory the store was opened on.
    pub fn data_dir(&self) -> &Path {
        &self.data_dir
    }

    /// Returns a fresh frame id: `frame-000001`, `frame-000002`, … strictly
    /// increasing across calls from any thread, and above every frame on disk when
    /// the store was opened or saved since.
    pub fn next_id(&self) -> String {
        format_id(self.next_number.fetch_add(1, Ordering::Relaxed))
    }

    /// Saves one frame, crash-safely, and returns the paths of its files in their
    /// final place: the metadata first, then the channels, then the extras, in the
    /// order given.
    ///
    /// Everything is validated and encoded in memory first, so an invalid frame writes
    /// nothing. The files are then written and synced in `frames/.tmp-<id>/`, which is
    /// renamed to `frames/<id>/`; `frames/` is synced last.
    ///
    /// # Errors
    ///
    /// [`StoreError::BadId`] for an id not of the form `frame-NNNNNN`,
    /// [`StoreError::ChannelNames`], [`StoreError::BadName`] or
    /// [`StoreError::Duplicate`] for names that do not make distinct plain file names,
    /// [`StoreError::Encode`] for a channel GSF refuses, [`StoreError::Exists`] if the
    /// frame exists or is being written, and [`StoreError::Io`] if writing fails (the
    /// temporary directory is then removed).
    pub fn save(&self, frame: &FrameFiles) -> Result<Vec<PathBuf>, StoreError> {
        let id = frame.id;
        let number = parse_id(id).ok_or_else(|| StoreError::BadId { id: id.to_owned() })?;
        let files = encode_frame(frame)?;

        let final_dir = self.frames_dir.join(id);
        if fs::symlink_metadata(&final_dir).is_ok() {
            return Err(StoreError::Exists {
                id: id.to_owned(),
                path: final_dir,
            });
        }
        let tmp_dir = self.frames_dir.join(format!("{TMP_PREFIX}{id}"));
        match fs::create_dir(&tmp_dir) {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {
                return Err(StoreError::Exists {
                    id: id.to_owned(),
                    path: tmp_dir,
                });
            }
            Err(e) => {
                return Err(io_error(
                    &format!("write frame {id} to"),
                    &self.frames_dir,
                    e,
                ));
            }
        }

        if let Err(e) = self.fill_and_rename(id, &files, &tmp_dir, &final_dir) {
            if let Err(cleanup) = fs::remove_dir_all(&tmp_dir)
                && cleanup.kind() != io::ErrorKind::NotFound
            {
                tracing::warn!(
                    path = %tmp_dir.display(),
                    error = %cleanup,
                    "cannot remove the temporary directory of a failed save; \
                     it will be removed when the store is next opened"
                );
            }
            return Err(e);
        }
        // An id given by the caller rather than by next_id must not be handed out again.
        self.next_number.fetch_max(number + 1, Ordering::Relaxed);
        Ok(files
            .into_iter()
            .map(|(name, _)| final_dir.join(name))
            .collect())
    }

    /// Writes `files` into `tmp_dir`, syncs them, renames `tmp_dir` to `final_dir` and
    /// syncs `frames/`.
    fn fill_and_rename(
        &self,
        id: &str,
        files: &[(String, Vec<u8>)],
        tmp_dir: &Path,
        final_dir: &Path,
    ) -> Result<(), StoreError> {
        let action = format!("write frame {id} to");
        for (name, bytes) in files {
            let path = tmp_dir.join(name);
            self.write_synced(&path, bytes)
                .map_err(|e| io_error(&action, &path, e))?;
        }
        self.durability
            .sync_dir(tmp_dir)
            .map_err(|e| io_error(&action, tmp_dir, e))?;
        match fs::rename(tmp_dir, final_dir) {
            Ok(()) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::AlreadyExists | io::ErrorKind::DirectoryNotEmpty
                ) =>
            {
                return Err(StoreError::Exists {
                    id: id.to_owned(),
                    path: final_dir.to_owned(),
                });
            }
            Err(e) => return Err(io_error(&action, final_dir, e)),
        }
        self.durability
            .sync_dir(&self.frames_dir)
            .map_err(|e| io_error(&action, &self.frames_dir, e))
    }

    /// Creates `path` (which must not exist), writes `bytes`, flushes and syncs it.
    fn write_synced(&self, path: &Path, bytes: &[u8]) -> io::Result<()> {
        let mut file = OpenOptions::new().write(true).create_new(true).open(path)?;
        file.write_all(bytes)?;
        file.flush()?;
        self.durability.sync_file(&file, path)
    }

    /// Whether `frames/` can still be used: it is a directory this process can list
    /// (one `opendir`, no entry read). A removed, unmounted or unreadable frames
    /// directory is found here rather than by the next frame's save.
    ///
    /// # Errors
    ///
    /// [`StoreError::Io`] with the operating system's reason.
    pub fn check_usable(&self) -> Result<(), StoreError> {
        fs::read_dir(&self.frames_dir)
            .map(drop)
            .map_err(|e| io_error("list the frames directory", &self.frames_dir, e))
    }

    /// The ids of every frame directory under a final name, newest (highest number)
    /// first, without reading any of them.
    ///
    /// # Errors
    ///
    /// [`StoreError::Io`] if `frames/` cannot be listed.
    pub fn ids(&self) -> Result<Vec<String>, StoreError> {
        let mut ids: Vec<(u64, String)> = entries(&self.frames_dir)?
            .into_iter()
            .filter(|(_, _, is_dir)| *is_dir)
            .filter_map(|(name, _, _)| parse_id(&name).map(|n| (n, name)))
            .collect();
        ids.sort_unstable_by_key(|&(number, _)| std::cmp::Reverse(number));
        Ok(ids.into_iter().map(|(_, id)| id).collect())
    }

    /// Returns the metadata of every complete frame, newest (highest number) first.
    ///
    /// A frame whose metadata is missing, unreadable or not valid JSON is skipped
    /// with a warning naming it; one bad frame never hides the others.
    ///
    /// # Errors
    ///
    /// [`StoreError::Io`] if `frames/` itself cannot be listed.
    pub fn list(&self) -> Result<Vec<Value>, StoreError> {
        let ids = self.ids()?;
        let mut frames = Vec::with_capacity(ids.len());
        for id in ids {
            match self.get(&id) {
                Ok(Some(meta)) => frames.push(meta),
                Ok(None) => tracing::warn!(
                    frame = %id,
                    path = %self.meta_path(&id).display(),
                    "skipping frame {id}: its metadata file is missing"
                ),
                Err(error) => tracing::warn!(
                    frame = %id,
                    %error,
                    "skipping frame {id}: its metadata cannot be read"
                ),
            }
        }
        Ok(frames)
    }

    /// Returns the metadata of frame `id`, or `None` if there is no such frame (or
    /// `id` is not a frame id at all).
    ///
    /// # Errors
    ///
    /// [`StoreError::Corrupt`] if the metadata is not valid JSON, [`StoreError::Io`]
    /// if it cannot be read.
    pub fn get(&self, id: &str) -> Result<Option<Value>, StoreError> {
        if parse_id(id).is_none() {
            return Ok(None);
        }
        self.frame_dir(id)?;
        read_json(&self.meta_path(id))
    }

    /// Returns the pixels of channel `channel` of frame `id` (row-major, as saved,
    /// narrowed to `f32` precision by the format), or `None` if the frame or the
    /// channel does not exist (or either name is invalid).
    ///
    /// # Errors
    ///
    /// [`StoreError::BadGsf`] if the file is not a valid GSF file, [`StoreError::Io`]
    /// if it cannot be read.
    pub fn read_channel(&self, id: &str, channel: &str) -> Result<Option<Vec<f64>>, StoreError> {
        if parse_id(id).is_none() || !valid_name(channel) {
            return Ok(None);
        }
        let path = self.frame_dir(id)?.join(format!("{id}-{channel}.gsf"));
        let Some(bytes) = read_optional(&path)? else {
            return Ok(None);
        };
        let data = gsf::read_gsf(&bytes).map_err(|error| StoreError::BadGsf {
            path: path.clone(),
            error,
        })?;
        Ok(Some(data.data.into_iter().map(f64::from).collect()))
    }

    /// Opens channel `channel` of frame `id` to be read line by line, after checking
    /// the whole file as [`Self::read_channel`] does (a damaged file is an error
    /// before any line is read), holding one chunk of it at a time: the lines of a
    /// frame of any size with bounded memory. `None` if the frame or the channel does
    /// not exist (or either name is invalid).
    ///
    /// # Errors
    ///
    /// [`StoreError::BadGsf`] if it does not read back as GSF,
    /// [`StoreError::NotAFile`] for a link or directory, [`StoreError::Io`] if it
    /// cannot be read.
    pub fn open_channel(&self, id: &str, channel: &str) -> Result<Option<ChannelFile>, StoreError> {
        if parse_id(id).is_none() || !valid_name(channel) {
            return Ok(None);
        }
        let path = self.frame_dir(id)?.join(format!("{id}-{channel}.gsf"));
        let Some((file, len)) = open_regular(&path)? else {
            return Ok(None);
        };
        let layout = gsf::check_gsf(&mut (&file).take(len)).map_err(|e| gsf_error(&path, e))?;
        Ok(Some(ChannelFile {
            file: CheckedFile::of(path, &file, len)?,
            layout,
        }))
    }

    /// Returns the extra JSON document `name` of frame `id`, or `None` if the frame
    /// or the extra does not exist (or either name is invalid).
    ///
    /// # Errors
    ///
    /// [`StoreError::Corrupt`] if the file is not valid JSON, [`StoreError::Io`] if it
    /// cannot be read.
    pub fn read_extra(&self, id: &str, name: &str) -> Result<Option<Value>, StoreError> {
        if parse_id(id).is_none() || !valid_name(name) {
            return Ok(None);
        }
        read_json(&self.frame_dir(id)?.join(format!("{id}-{name}.json")))
    }

    /// Saves a small state document as `data_dir/<name>.json`, atomically: it is
    /// written and synced under a temporary name in `data_dir/`, renamed over the old
    /// file, and `data_dir/` synced. A reader sees the old or the new document, never
    /// a mix. `name` may be given with or without `.json` (`fit` and `fit.json` are the
    /// same file).
    ///
    /// # Errors
    ///
    /// [`StoreError::BadName`] for a name that is not a plain file stem,
    /// [`StoreError::Io`] if writing fails.
    pub fn save_state(&self, name: &str, value: &Value) -> Result<(), StoreError> {
        let (stem, path) = self.state_path(name)?;
        let tmp = self.data_dir.join(format!(
            "{TMP_PREFIX}{stem}.json.{}-{}",
            std::process::id(),
            STATE_TMP_SEQ.fetch_add(1, Ordering::Relaxed)
        ));
        let action = "save state file";
        let result = self
            .write_synced(&tmp, &json_bytes(value))
            .map_err(|e| io_error(action, &tmp, e))
            .and_then(|()| fs::rename(&tmp, &path).map_err(|e| io_error(action, &path, e)));
        if let Err(e) = result {
            // Best effort: a leftover is removed by the next open anyway.
            let _ = fs::remove_file(&tmp);
            return Err(e);
        }
        self.durability
            .sync_dir(&self.data_dir)
            .map_err(|e| io_error(action, &self.data_dir, e))
    }

    /// Loads the state document `name` saved by [`FrameStore::save_state`], or `None`
    /// if it was never saved.
    ///
    /// # Errors
    ///
    /// [`StoreError::BadName`] for a name that is not a plain file stem,
    /// [`StoreError::Corrupt`] (naming the file) if it is not valid JSON,
    /// [`StoreError::Io`] if it cannot be read.
    pub fn load_state(&self, name: &str) -> Result<Option<Value>, StoreError> {
        read_json(&self.state_path(name)?.1)
    }

    /// The directory holding one file per recent prescan (`data_dir/prescans`).
    pub fn prescans_dir(&self) -> &Path {
        &self.prescans_dir
    }

    /// Saves prescan `id` as `prescans/<seq>-<id>.json`, crash-safely (written and
    /// synced under a `.tmp-` name, renamed, `prescans/` synced), `seq` a sequence
    /// number above every prescan file on disk; then removes the oldest prescan files
    /// (lowest numbers) beyond the newest `keep` and returns their paths.
    ///
    /// # Errors
    ///
    /// [`StoreError::BadName`] for an id that is not a plain file stem,
    /// [`StoreError::Io`] if writing or removing fails (a prescan written but whose
    /// older ones could not be removed stays saved).
    pub fn save_prescan(
        &self,
        id: &str,
        value: &Value,
        keep: NonZeroUsize,
    ) -> Result<Vec<PathBuf>, StoreError> {
        if !valid_name(id) {
            return Err(StoreError::BadName {
                what: "prescan",
                name: id.to_owned(),
            });
        }
        let seq = self.next_prescan_seq.fetch_add(1, Ordering::Relaxed);
        let name = format!("{seq:0PRESCAN_SEQ_DIGITS$}-{id}.json");
        let path = self.prescans_dir.join(&name);
        let tmp = self.prescans_dir.join(format!("{TMP_PREFIX}{name}"));
        let action = format!("save prescan {id} to");
        let result = self
            .write_synced(&tmp, &json_bytes(value))
            .map_err(|e| io_error(&action, &tmp, e))
            .and_then(|()| fs::rename(&tmp, &path).map_err(|e| io_error(&action, &path, e)));
        if let Err(e) = result {
            // Best effort: a leftover is removed by the next open anyway.
            let _ = fs::remove_file(&tmp);
            return Err(e);
        }
        self.durability
            .sync_dir(&self.prescans_dir)
            .map_err(|e| io_error(&action, &self.prescans_dir, e))?;

        let files = self.prescan_files()?;
        let excess = files.len().saturating_sub(keep.get());
        let mut removed = Vec::with_capacity(excess);
        for (_, path) in files.into_iter().take(excess) {
            fs::remove_file(&path).map_err(|e| io_error("remove the oldest prescan", &path, e))?;
            removed.push(path);
        }
        if !removed.is_empty() {
            self.durability
                .sync_dir(&self.prescans_dir)
                .map_err(|e| io_error("remove the oldest prescan", &self.prescans_dir, e))?;
        }
        Ok(removed)
    }

    /// The saved prescans, oldest first, at most the newest `keep`. A file that cannot
    /// be read or is not valid JSON is skipped with a warning naming it.
    ///
    /// # Errors
    ///
    /// [`StoreError::Io`] if `prescans/` cannot be listed.
    pub fn load_prescans(&self, keep: usize) -> Result<Vec<Value>, StoreError> {
        let files = self.prescan_files()?;
        let skip = files.len().saturating_sub(keep);
        let mut prescans = Vec::with_capacity(files.len() - skip);
        for (_, path) in files.into_iter().skip(skip) {
            match read_json(&path) {
                Ok(Some(value)) => prescans.push(value),
                // Removed since it was listed.
                Ok(None) => {}
                Err(error) => tracing::warn!(
                    path = %path.display(),
                    %error,
                    "skipping a saved prescan: it cannot be read"
                ),
            }
        }
        Ok(prescans)
    }

    /// `(sequence number, path)` of every prescan file, oldest (lowest number) first.
    fn prescan_files(&self) -> Result<Vec<(u64, PathBuf)>, StoreError> {
        let mut files: Vec<(u64, PathBuf)> = entries(&self.prescans_dir)?
            .into_iter()
            .filter(|(_, _, is_dir)| !is_dir)
            .filter_map(|(name, path, _)| parse_prescan_file(&name).map(|seq| (seq, path)))
            .collect();
        files.sort_unstable_by_key(|&(seq, _)| seq);
        Ok(files)
    }

    /// Opens file `file` of frame `id` for a download, with its length: only a name
    /// the store itself makes for that frame (`<id>.json`, `<id>-<channel>.gsf`,
    /// `<id>-<extra>.json`), only a regular file (a symbolic link, a directory or a
    /// FIFO under that name is refused), in a frame directory that is not a link.
    /// `None` if the id or name is not one the store makes, or there is no such file.
    ///
    /// # Errors
    ///
    /// [`StoreError::NotAFile`] for a link, directory or other non-file,
    /// [`StoreError::Io`] if it cannot be opened.
    pub fn open_frame_file(&self, id: &str, file: &str) -> Result<Option<FrameFile>, StoreError> {
        if parse_id(id).is_none() || !is_frame_file_name(id, file) {
            return Ok(None);
        }
        let path = self.frame_dir(id)?.join(file);
        Ok(open_regular(&path)?.map(|(file, len)| FrameFile { path, file, len }))
    }

    /// `frames/<id>/`, refused if it is a symbolic link (the store makes directories).
    fn frame_dir(&self, id: &str) -> Result<PathBuf, StoreError> {
        let dir = self.frames_dir.join(id);
        match fs::symlink_metadata(&dir) {
            Ok(m) if m.file_type().is_symlink() => Err(StoreError::NotAFile {
                path: dir,
                what: "a symbolic link",
            }),
            _ => Ok(dir),
        }
    }

    /// `frames/<id>/<id>.json`.
    fn meta_path(&self, id: &str) -> PathBuf {
        self.frames_dir.join(id).join(format!("{id}.json"))
    }

    /// The stem and `data_dir/<stem>.json` of a state name given as `stem` or
    /// `stem.json`.
    fn state_path<'n>(&self, name: &'n str) -> Result<(&'n str, PathBuf), StoreError> {
        let stem = name.strip_suffix(".json").unwrap_or(name);
        if !valid_name(stem) {
            return Err(StoreError::BadName {
                what: "state",
                name: name.to_owned(),
            });
        }
        Ok((stem, self.data_dir.join(format!("{stem}.json"))))
    }
}

/// Validates the names of `frame` and encodes all its files in memory:
/// `(file name, bytes)`, metadata first, then channels, then extras.
fn encode_frame(frame: &FrameFiles) -> Result<Vec<(String, Vec<u8>)>, StoreError> {
    let id = frame.id;
    if frame.channels.len() != frame.channel_names.len() {
        return Err(StoreError::ChannelNames {
            id: id.to_owned(),
            channels: frame.channels.len(),
            names: frame.channel_names.len(),
        });
    }
    let mut files = vec![(format!("{id}.json"), json_bytes(frame.meta))];

    let mut seen: Vec<&str> = Vec::new();
    for (image, &name) in frame.channels.iter().zip(frame.channel_names) {
        check_new_name(id, "channel", name, &mut seen)?;
        let bytes = gsf::encode(image).map_err(|error| StoreError::Encode {
            id: id.to_owned(),
            channel: name.to_owned(),
            error,
        })?;
        files.push((format!("{id}-{name}.gsf"), bytes));
    }
    seen.clear();
    for &(name, value) in frame.extra_json {
        check_new_name(id, "extra", name, &mut seen)?;
        files.push((format!("{id}-{name}.json"), json_bytes(value)));
    }
    Ok(files)
}

/// Refuses `name` if it is not a plain file stem or is already in `seen`; else adds it.
fn check_new_name<'n>(
    id: &str,
    what: &'static str,
    name: &'n str,
    seen: &mut Vec<&'n str>,
) -> Result<(), StoreError> {
    if !valid_name(name) {
        return Err(StoreError::BadName {
            what,
            name: name.to_owned(),
        });
    }
    if seen.contains(&name) {
        return Err(StoreError::Duplicate {
            id: id.to_owned(),
            what,
            name: name.to_owned(),
        });
    }
    seen.push(name);
    Ok(())
}

/// True if and only if `name` is 1..=64 ASCII letters, digits, `_` or `-`: a file
/// stem that cannot climb out of its directory or hide as a dot file.
fn valid_name(name: &str) -> bool {
    (1..=MAX_NAME_LEN).contains(&name.len())
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

/// The number of frame id `id` (`frame-000042` → 42), or `None` if `id` is not
/// exactly a frame id as [`FrameStore::next_id`] makes them.
pub fn frame_number(id: &str) -> Option<u64> {
    parse_id(id)
}

/// `frame-` and the number, zero-padded to six digits.
fn format_id(number: u64) -> String {
    format!("{ID_PREFIX}{number:0ID_DIGITS$}")
}

/// The number of a frame id, if and only if `id` is exactly what [`format_id`] makes
/// of it (so `frame-01`, `frame-+00001` or `frame-000001/..` are not ids).
fn parse_id(id: &str) -> Option<u64> {
    let digits = id.strip_prefix(ID_PREFIX)?;
    if digits.len() < ID_DIGITS || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let number: u64 = digits.parse().ok()?;
    (format_id(number) == id).then_some(number)
}

/// The sequence number of a prescan file name `<seq>-<id>.json`, if it is one.
fn parse_prescan_file(name: &str) -> Option<u64> {
    let stem = name.strip_suffix(".json")?;
    let (seq, id) = stem.split_once('-')?;
    if seq.len() < PRESCAN_SEQ_DIGITS || !seq.bytes().all(|b| b.is_ascii_digit()) || !valid_name(id)
    {
        return None;
    }
    seq.parse().ok()
}

/// Pretty JSON with a final newline; formatting a `Value` cannot fail.
fn json_bytes(value: &Value) -> Vec<u8> {
    format!("{value:#}\n").into_bytes()
}

/// `(file name, path, is a directory)` of every entry of `dir` whose name is UTF-8.
fn entries(dir: &Path) -> Result<Vec<(String, PathBuf, bool)>, StoreError> {
    let action = "list";
    let mut out = Vec::new();
    for entry in fs::read_dir(dir).map_err(|e| io_error(action, dir, e))? {
        let entry = entry.map_err(|e| io_error(action, dir, e))?;
        let Ok(name) = entry.file_name().into_string() else {
            continue;
        };
        let is_dir = entry
            .file_type()
            .map_err(|e| io_error(action, &entry.path(), e))?
            .is_dir();
        out.push((name, entry.path(), is_dir));
    }
    Ok(out)
}

/// Removes a `.tmp-` file or directory left by an interrupted write.
fn remove_leftover(path: &Path, is_dir: bool) -> Result<(), StoreError> {
    let result = if is_dir {
        fs::remove_dir_all(path)
    } else {
        fs::remove_file(path)
    };
    result.map_err(|e| io_error("remove the leftover of an interrupted write", path, e))
}

/// A stored file opened for reading by [`FrameStore::open_frame_file`]: a regular
/// file, its length when it was opened.
#[derive(Debug)]
pub struct FrameFile {
    path: PathBuf,
    file: fs::File,
    len: u64,
}

impl FrameFile {
    /// Its length in bytes when it was opened.
    pub fn len(&self) -> u64 {
        self.len
    }

    /// True if it was empty when it was opened.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Checks it whole (as long as it was when opened) as a reader of the frame checks
    /// it, holding one chunk of it at a time, and returns it to be streamed: a GSF
    /// file must read back as GSF, a JSON file must parse. A damaged file is an error,
    /// never its bytes.
    ///
    /// # Errors
    ///
    /// [`StoreError::BadGsf`], [`StoreError::Corrupt`], or [`StoreError::Io`] if it
    /// cannot be read.
    pub fn checked(self) -> Result<CheckedFile, StoreError> {
        let mut whole = (&self.file).take(self.len);
        if self.path.extension().is_some_and(|e| e == "gsf") {
            gsf::check_gsf(&mut whole).map_err(|e| gsf_error(&self.path, e))?;
        } else {
            // Parsed as it is read (white space only after the document, as from_slice
            // has it), strings and all discarded.
            let reader = io::BufReader::with_capacity(64 * 1024, whole);
            serde_json::from_reader::<_, serde::de::IgnoredAny>(reader).map_err(
                |error| match error.io_error_kind() {
                    Some(kind) => io_error("read", &self.path, io::Error::new(kind, error)),
                    None => StoreError::Corrupt {
                        path: self.path.clone(),
                        error,
                    },
                },
            )?;
        }
        CheckedFile::of(self.path, &self.file, self.len)
    }
}

/// A stored file checked whole, read again by position without being held open: an
/// answer that streams it holds no file descriptor between two reads (a thousand
/// unread replays would otherwise hold two thousand, and the daemon's descriptors are
/// shared with its clients' connections and the frames it saves). Each read opens
/// the file as the store opens every file (no link, only a regular file) and refuses
/// one that is not the file checked.
#[derive(Debug, Clone)]
pub struct CheckedFile {
    path: PathBuf,
    /// The file checked: see [`identity`].
    id: FileIdentity,
    len: u64,
}

impl CheckedFile {
    /// `file`, open at `path` and checked `len` bytes long.
    fn of(path: PathBuf, file: &fs::File, len: u64) -> Result<Self, StoreError> {
        let meta = file.metadata().map_err(|e| io_error("read", &path, e))?;
        Ok(Self {
            path,
            id: identity(&meta),
            len,
        })
    }

    /// Its length when it was checked.
    pub fn len(&self) -> u64 {
        self.len
    }

    /// True if it was empty when it was checked.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The file checked, opened again.
    ///
    /// # Errors
    ///
    /// [`StoreError::Changed`] if another file (or none) is at its path now, as the
    /// store's other opens fail.
    fn reopen(&self) -> Result<fs::File, StoreError> {
        let changed = || StoreError::Changed {
            path: self.path.clone(),
        };
        let (file, len) = open_regular(&self.path)?.ok_or_else(changed)?;
        let meta = file
            .metadata()
            .map_err(|e| io_error("read", &self.path, e))?;
        if identity(&meta) != self.id || len < self.len {
            return Err(changed());
        }
        Ok(file)
    }

    /// Up to `max` bytes from `offset`, fewer only at the end of the length checked.
    ///
    /// # Errors
    ///
    /// [`StoreError::Changed`] for a file replaced or shortened since its check,
    /// [`StoreError::Io`] if it cannot be read.
    pub fn read_at(&self, offset: u64, max: usize) -> Result<Vec<u8>, StoreError> {
        use std::os::unix::fs::FileExt;
        let file = self.reopen()?;
        let want = (self.len.saturating_sub(offset)).min(max as u64) as usize;
        let mut bytes = vec![0; want];
        file.read_exact_at(&mut bytes, offset)
            .map_err(|e| match e.kind() {
                io::ErrorKind::UnexpectedEof => StoreError::Changed {
                    path: self.path.clone(),
                },
                _ => io_error("read", &self.path, e),
            })?;
        Ok(bytes)
    }
}

/// What tells the file checked from another at its path: its device and inode, and
/// its status-change time, which any write, truncation or replacement under a reused
/// inode number moves, to the file system's clock granularity (the store never writes
/// a saved file again). On a network or
/// FUSE file system that does not keep inode numbers from one open to the next, a
/// streamed answer would end with [`StoreError::Changed`].
type FileIdentity = (u64, u64, i64, i64);

/// The [`FileIdentity`] of `meta`.
fn identity(meta: &fs::Metadata) -> FileIdentity {
    use std::os::unix::fs::MetadataExt;
    (meta.dev(), meta.ino(), meta.ctime(), meta.ctime_nsec())
}

/// A channel of a stored frame opened by [`FrameStore::open_channel`], checked whole,
/// read a line at a time.
#[derive(Debug, Clone)]
pub struct ChannelFile {
    file: CheckedFile,
    layout: gsf::GsfLayout,
}

impl ChannelFile {
    /// Pixels per line and lines, from its header.
    pub fn size(&self) -> (usize, usize) {
        (self.layout.x_res, self.layout.y_res)
    }

    /// Line `line`, in the file's unit (m for a height).
    ///
    /// # Errors
    ///
    /// [`StoreError::BadGsf`] for a line past the last or a pixel damaged since the
    /// check, [`StoreError::Changed`] for a file replaced or shortened since,
    /// [`StoreError::Io`] if it cannot be read.
    pub fn line(&self, line: usize) -> Result<Vec<f64>, StoreError> {
        let mut file = self.file.reopen()?;
        let row = gsf::read_row(&mut file, &self.layout, line)
            .map_err(|e| gsf_error(&self.file.path, e))?;
        Ok(row.into_iter().map(f64::from).collect())
    }
}

/// A GSF error reading `path` as the store reports it: the reader's own failure is
/// I/O, anything else a damaged file.
fn gsf_error(path: &Path, error: gsf::GsfError) -> StoreError {
    match error {
        gsf::GsfError::Read(e) => io_error("read", path, e),
        error => StoreError::BadGsf {
            path: path.to_owned(),
            error,
        },
    }
}

/// True if `file` is a name the store makes for a file of frame `id`: `<id>.json`,
/// `<id>-<name>.gsf` or `<id>-<name>.json` with a valid name.
fn is_frame_file_name(id: &str, file: &str) -> bool {
    if file.strip_prefix(id) == Some(".json") {
        return true;
    }
    let Some(rest) = file.strip_prefix(id).and_then(|r| r.strip_prefix('-')) else {
        return false;
    };
    rest.strip_suffix(".gsf")
        .or_else(|| rest.strip_suffix(".json"))
        .is_some_and(valid_name)
}

/// Opens `path` for reading if it is a regular file, with its length; `None` if it
/// does not exist. Not followed if it is a symbolic link (`O_NOFOLLOW`), and not
/// waited on if it is a FIFO (`O_NONBLOCK`, which a regular file's reads ignore): a
/// link, a directory or anything else is [`StoreError::NotAFile`].
fn open_regular(path: &Path) -> Result<Option<(fs::File, u64)>, StoreError> {
    use std::os::unix::fs::OpenOptionsExt;
    let opened = OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK)
        .open(path);
    let file = match opened {
        Ok(file) => file,
        Err(e)
            if matches!(
                e.kind(),
                io::ErrorKind::NotFound | io::ErrorKind::NotADirectory
            ) =>
        {
            return Ok(None);
        }
        Err(e) if e.raw_os_error() == Some(libc::ELOOP) => {
            return Err(StoreError::NotAFile {
                path: path.to_owned(),
                what: "a symbolic link",
            });
        }
        Err(e) => return Err(io_error("read", path, e)),
    };
    let meta = file.metadata().map_err(|e| io_error("read", path, e))?;
    if !meta.file_type().is_file() {
        return Err(StoreError::NotAFile {
            path: path.to_owned(),
            what: if meta.is_dir() {
                "a directory"
            } else {
                "something other than a file"
            },
        });
    }
    Ok(Some((file, meta.len())))
}

/// The bytes of the regular file `path`, or `None` if it does not exist.
fn read_optional(path: &Path) -> Result<Option<Vec<u8>>, StoreError> {
    let Some((mut file, len)) = open_regular(path)? else {
        return Ok(None);
    };
    let mut bytes = Vec::with_capacity(len as usize);
    file.read_to_end(&mut bytes)
        .map_err(|e| io_error("read", path, e))?;
    Ok(Some(bytes))
}

/// The JSON document in `path`, or `None` if it does not exist.
fn read_json(path: &Path) -> Result<Option<Value>, StoreError> {
    let Some(bytes) = read_optional(path)? else {
        return Ok(None);
    };
    serde_json::from_slice(&bytes)
        .map(Some)
        .map_err(|error| StoreError::Corrupt {
            path: path.to_owned(),
            error,
        })
}

/// `message` with every path under `data_dir` given relative to it
/// (`/srv/postfit/data/frames/.tmp-frame-000001` → `frames/.tmp-frame-000001`, and
/// the data directory itself as `the data directory`): what a client may be shown of
/// an error, without the server's own directories.
pub fn relative_to(message: &str, data_dir: &Path) -> String {
    let dir = data_dir.display().to_string();
    let dir = dir.trim_end_matches('/');
    if dir.is_empty() {
        return message.to_owned();
    }
    message
        .replace(&format!("{dir}/"), "")
        .replace(dir, "the data directory")
}

/// A [`StoreError::Io`].
fn io_error(action: &str, path: &Path, error: io::Error) -> StoreError {
    StoreError::Io {
        action: action.to_owned(),
        path: path.to_owned(),
        error,
    }
}

/// `[storage]`: where frames, prescans and the last good fit live.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StorageSettings {
    /// The data directory (created if missing).
    pub data_dir: PathBuf,
    /// The most recent prescans kept, in memory for `GetPrescan` and on disk in
    /// `data_dir/prescans/` (restored at start); the oldest beyond are dropped. At
    /// least 1.
    pub prescans_kept: NonZeroUsize,
}

/// Prescans kept by default: at 4 lines/s and 100 kHz a prescan file is about
/// 0.65 MB, 64 of them about 40 MB.
pub const DEFAULT_PRESCANS_KEPT: NonZeroUsize = NonZeroUsize::new(64).unwrap();

impl Default for StorageSettings {
    fn default() -> Self {
        Self {
            data_dir: PathBuf::from("data"),
            prescans_kept: DEFAULT_PRESCANS_KEPT,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A checked file is read again by position from its path, and refused once the
    /// path holds another file or a shorter one.
    /// `path` opened and checked as a download opens and checks it.
    fn check(path: &Path) -> Result<CheckedFile, StoreError> {
        let (file, len) = open_regular(path).unwrap().unwrap();
        FrameFile {
            path: path.to_owned(),
            file,
            len,
        }
        .checked()
    }

    #[test]
    fn a_checked_file_refuses_a_replaced_or_shortened_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.json");
        fs::write(&path, b"[1, 2, 3]").unwrap();
        let checked = check(&path).unwrap();
        assert_eq!(checked.read_at(0, 4).unwrap(), b"[1, ");
        assert_eq!(checked.read_at(4, 100).unwrap(), b"2, 3]");
        assert_eq!(checked.read_at(9, 100).unwrap(), b"");
        // Replaced by a file of the same bytes: another inode, refused.
        let copy = dir.path().join("copy");
        fs::write(&copy, b"[1, 2, 3]").unwrap();
        fs::rename(&copy, &path).unwrap();
        assert!(matches!(
            checked.read_at(0, 4),
            Err(StoreError::Changed { .. })
        ));
        // The same file shortened.
        let checked = check(&path).unwrap();
        fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .unwrap()
            .set_len(5)
            .unwrap();
        assert!(matches!(
            checked.read_at(0, 4),
            Err(StoreError::Changed { .. })
        ));
        // A file that is not JSON is refused at the check.
        fs::write(&path, b"[1, 2,").unwrap();
        let err = check(&path).unwrap_err();
        assert!(matches!(err, StoreError::Corrupt { .. }), "{err}");
    }

    #[test]
    fn messages_name_paths_relative_to_the_data_directory() {
        let dir = Path::new("/srv/postfit/data");
        assert_eq!(
            relative_to(
                "cannot create /srv/postfit/data/frames/.tmp-frame-000001: No space left on device; check storage.data_dir",
                dir
            ),
            "cannot create frames/.tmp-frame-000001: No space left on device; check storage.data_dir"
        );
        assert_eq!(
            relative_to("cannot list /srv/postfit/data: gone", dir),
            "cannot list the data directory: gone"
        );
        assert_eq!(relative_to("/etc/x", dir), "/etc/x");
    }

    #[test]
    fn ids_are_zero_padded_and_parse_back() {
        assert_eq!(format_id(1), "frame-000001");
        assert_eq!(format_id(1_234_567), "frame-1234567");
        for n in [0, 1, 42, 999_999, 1_000_000, u64::MAX] {
            assert_eq!(parse_id(&format_id(n)), Some(n));
        }
    }

    #[test]
    fn non_canonical_and_traversing_ids_are_refused() {
        for id in [
            "",
            "frame-",
            "frame-1",
            "frame-00001",
            "frame-0000001",
            "frame-+00001",
            "frame-00000a",
            "frame-000001/",
            "frame-000001/../x",
            "../frame-000001",
            ".tmp-frame-000001",
            "Frame-000001",
            "frame-99999999999999999999999",
        ] {
            assert_eq!(parse_id(id), None, "{id:?}");
        }
    }

    #[test]
    fn names_must_be_plain_stems() {
        for good in ["trace", "retrace", "truth", "fit", "a-b_9"] {
            assert!(valid_name(good), "{good}");
        }
        let long = "x".repeat(MAX_NAME_LEN + 1);
        for bad in [
            "",
            ".",
            "..",
            "a/b",
            "a.b",
            ".hidden",
            "é",
            " x",
            long.as_str(),
        ] {
            assert!(!valid_name(bad), "{bad:?}");
        }
    }

    #[test]
    fn prescans_are_kept_newest_last_up_to_the_bound_across_reopening() {
        let dir = tempfile::tempdir().unwrap();
        let keep = NonZeroUsize::new(2).unwrap();
        let store = FrameStore::open(dir.path()).unwrap();
        for n in 1..=3 {
            let removed = store
                .save_prescan(&format!("p-{n}"), &serde_json::json!({ "n": n }), keep)
                .unwrap();
            assert_eq!(removed.len(), usize::from(n == 3), "after {n}");
        }
        let numbers = |store: &FrameStore, keep| -> Vec<i64> {
            let loaded = store.load_prescans(keep).unwrap();
            loaded.iter().map(|v| v["n"].as_i64().unwrap()).collect()
        };
        assert_eq!(numbers(&store, 10), [2, 3]);
        // A write a crash interrupted is removed on opening; numbering goes on above
        // the files on disk.
        let leftover = store.prescans_dir().join(".tmp-000004-p-4.json");
        fs::write(&leftover, b"{").unwrap();
        drop(store);
        let store = FrameStore::open(dir.path()).unwrap();
        assert!(!leftover.exists());
        store
            .save_prescan("p-4", &serde_json::json!({ "n": 4 }), keep)
            .unwrap();
        assert_eq!(numbers(&store, 10), [3, 4]);
        assert_eq!(numbers(&store, 1), [4], "the newest when fewer are kept");
        let mut names: Vec<String> = entries(store.prescans_dir())
            .unwrap()
            .into_iter()
            .map(|(name, _, _)| name)
            .collect();
        names.sort();
        assert_eq!(names, ["000003-p-3.json", "000004-p-4.json"]);
        assert!(matches!(
            store.save_prescan("../x", &Value::Null, keep),
            Err(StoreError::BadName { .. })
        ));
    }

    #[test]
    fn errors_tell_the_user_what_to_do() {
        let io = io_error(
            "write frame frame-000001 to",
            Path::new("/x/frames"),
            io::Error::from(io::ErrorKind::PermissionDenied),
        );
        let text = io.to_string();
        assert!(
            text.starts_with("cannot write frame frame-000001 to /x/frames: "),
            "{text}"
        );
        assert!(text.ends_with("; check storage.data_dir"), "{text}");
        let bad_id = StoreError::BadId { id: "x".into() };
        assert!(bad_id.to_string().contains("frame-000001"));
    }
}
