//! The frame index: the metadata of every stored frame, in memory, so that
//! `ListFrames`, `GetFrame` and the metrics answer without reading a file.
//!
//! It is built once when the daemon starts, by reading every frame's metadata file
//! (a file that cannot be read or parsed is logged with its reason and counted, never
//! silently dropped), and from then on updated by the frame writer the moment a frame
//! becomes durable — before the device publishes the frame's `FRAME_COMPLETED` and
//! `JOB_ENDED`, so a client that saw either finds the frame listed. Frames are only
//! ever added: the daemon never deletes one.

use std::collections::BTreeMap;
use std::sync::{Arc, RwLock};

use super::store::{FrameStore, StoreError, frame_number};
use crate::records::FrameMeta;

/// The metadata of every stored frame, by frame number. Shareable between threads.
#[derive(Debug, Default)]
pub struct FrameIndex {
    /// Frame number → metadata.
    frames: RwLock<BTreeMap<u64, Arc<FrameMeta>>>,
    /// Frame directories whose metadata could not be read at start.
    unreadable_at_start: u64,
}

impl FrameIndex {
    /// An index of no frames.
    pub fn new() -> Self {
        Self::default()
    }

    /// Reads the metadata of every frame in `store` (blocking file I/O: call it at
    /// start, off any async worker). A frame whose metadata is missing, unreadable,
    /// not valid JSON, not frame metadata or of another frame is left out with a
    /// warning naming it and its reason, and counted in
    /// [`FrameIndex::unreadable_at_start`].
    ///
    /// # Errors
    ///
    /// [`StoreError::Io`] if `frames/` itself cannot be listed.
    pub fn scan(store: &FrameStore) -> Result<Self, StoreError> {
        let mut frames = BTreeMap::new();
        let mut unreadable = 0u64;
        for id in store.ids()? {
            let Some(number) = frame_number(&id) else {
                continue;
            };
            match Self::read_meta(store, &id) {
                Ok(meta) => {
                    frames.insert(number, Arc::new(meta));
                }
                Err(reason) => {
                    unreadable += 1;
                    tracing::warn!(
                        frame = %id,
                        %reason,
                        "frame {id} is left out of the frame list: {reason}; move it out of storage.data_dir or repair it, then restart"
                    );
                }
            }
        }
        if unreadable > 0 {
            tracing::warn!(
                count = unreadable,
                indexed = frames.len(),
                "some stored frames have unreadable metadata (counted in postfit_store_unreadable_frames)"
            );
        }
        Ok(Self {
            frames: RwLock::new(frames),
            unreadable_at_start: unreadable,
        })
    }

    /// The metadata of frame `id` as stored, or why it is not usable.
    fn read_meta(store: &FrameStore, id: &str) -> Result<FrameMeta, String> {
        let value = store
            .get(id)
            .map_err(|e| e.to_string())?
            .ok_or_else(|| "its metadata file is missing".to_string())?;
        let meta: FrameMeta = serde_json::from_value(value)
            .map_err(|e| format!("its metadata is not frame metadata ({e})"))?;
        if meta.id != id {
            return Err(format!("its metadata is that of frame {}", meta.id));
        }
        Ok(meta)
    }

    /// Adds a frame that has just become durable (or replaces one of the same id).
    pub fn insert(&self, meta: Arc<FrameMeta>) {
        let Some(number) = frame_number(&meta.id) else {
            tracing::error!(frame = %meta.id, "not indexing a frame whose id is not a frame id");
            return;
        };
        self.write().insert(number, meta);
    }

    /// The metadata of frame `id`, if it is stored.
    pub fn get(&self, id: &str) -> Option<Arc<FrameMeta>> {
        let number = frame_number(id)?;
        self.read().get(&number).cloned()
    }

    /// A page of at most `size` frames, newest (highest number) first: the newest
    /// frames for `before` = `None`, else those numbered below `before`. The second
    /// value is whether older frames remain after the page: then the next page is the
    /// one before the last frame's number. A frame added between two pages is newer
    /// than every frame listed so far, so it changes no later page. Only frames that
    /// `keep` accepts are listed (and counted for `more`).
    pub fn page(
        &self,
        before: Option<u64>,
        size: usize,
        keep: impl Fn(&FrameMeta) -> bool,
    ) -> (Vec<Arc<FrameMeta>>, bool) {
        let frames = self.read();
        let older = match before {
            Some(number) => frames.range(..number),
            None => frames.range(..),
        };
        let mut page: Vec<_> = older
            .rev()
            .filter(|(_, meta)| keep(meta))
            .take(size.saturating_add(1))
            .map(|(_, meta)| meta.clone())
            .collect();
        let more = page.len() > size;
        page.truncate(size);
        (page, more)
    }

    /// How many frames are indexed.
    pub fn len(&self) -> usize {
        self.read().len()
    }

    /// Whether no frame is indexed.
    pub fn is_empty(&self) -> bool {
        self.read().is_empty()
    }

    /// Frame directories left out at start because their metadata was unreadable.
    pub fn unreadable_at_start(&self) -> u64 {
        self.unreadable_at_start
    }

    /// The map for reading; a writer that panicked left it consistent (inserts are
    /// single operations), so a poisoned lock is still used.
    fn read(&self) -> std::sync::RwLockReadGuard<'_, BTreeMap<u64, Arc<FrameMeta>>> {
        self.frames.read().unwrap_or_else(|e| e.into_inner())
    }

    /// The map for writing.
    fn write(&self) -> std::sync::RwLockWriteGuard<'_, BTreeMap<u64, Arc<FrameMeta>>> {
        self.frames.write().unwrap_or_else(|e| e.into_inner())
    }
}
