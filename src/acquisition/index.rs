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

/// Most frames one [`FrameIndex::page`] looks at.
pub const MAX_EXAMINED: usize = 10_000;

/// A page of the index.
#[derive(Debug, Default)]
pub struct Page {
    /// The frames, newest first.
    pub frames: Vec<Arc<FrameMeta>>,
    /// The id of the frame the next page continues below; `None` on the last page.
    pub next: Option<String>,
}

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

    /// A page of at most `size` frames that `keep` accepts, newest (highest number)
    /// first: the newest for `before` = `None`, else those numbered below `before`.
    /// At most [`MAX_EXAMINED`] frames are looked at: a filter that matches few of
    /// many frames gets a short page (or none) and a way on, not a walk over the
    /// whole index under its lock. [`Page::next`] names the frame the next page
    /// continues below: the last one listed when more match, or the last one looked
    /// at when the look stopped at the bound; `None` when no older frame is left. A
    /// frame added between two pages is newer than every frame listed so far, so it
    /// changes no later page.
    pub fn page(
        &self,
        before: Option<u64>,
        size: usize,
        keep: impl Fn(&FrameMeta) -> bool,
    ) -> Page {
        let frames = self.read();
        let older = match before {
            Some(number) => frames.range(..number),
            None => frames.range(..),
        };
        let mut page = Page::default();
        for (examined, (_, meta)) in older.rev().enumerate() {
            if examined == MAX_EXAMINED {
                return page;
            }
            if keep(meta) {
                if page.frames.len() == size {
                    page.next = page.frames.last().map(|m| m.id.clone());
                    return page;
                }
                page.frames.push(meta.clone());
            }
            page.next = Some(meta.id.clone());
        }
        page.next = None;
        page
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

#[cfg(test)]
mod tests {
    use super::*;
    use postfit_core::scan::DriveMode;

    /// Frame `n`'s metadata, in `mode`.
    fn meta(n: u64, mode: DriveMode) -> Arc<FrameMeta> {
        let settings = postfit_core::scan::ScanSettings {
            drive_mode: mode,
            ..Default::default()
        };
        Arc::new(
            serde_json::from_value(serde_json::json!({
                "id": format!("frame-{n:06}"),
                "created_at": "2026-01-01T00:00:00Z",
                "settings": settings,
                "prescan_id": null,
                "started_device_s": 0.0,
                "duration_s": 1.0,
                "prescan_duration_s": 0.0,
                "drift_since_previous_fit_v": null,
                "files": [],
                "pixels": 8,
                "lines": 8,
                "warnings": [],
            }))
            .expect("a frame's metadata"),
        )
    }

    fn ids(page: &Page) -> Vec<&str> {
        page.frames.iter().map(|m| m.id.as_str()).collect()
    }

    #[test]
    fn a_page_looks_at_a_bounded_number_of_frames_and_goes_on_where_it_stopped() {
        // Only the oldest of MAX_EXAMINED + 5 frames is open loop.
        let index = FrameIndex::new();
        let total = MAX_EXAMINED as u64 + 5;
        for n in 1..=total {
            let mode = if n == 1 {
                DriveMode::OpenLoop
            } else {
                DriveMode::Postfit
            };
            index.insert(meta(n, mode));
        }
        let open = |m: &FrameMeta| m.settings.drive_mode == DriveMode::OpenLoop;
        // The first look stops at the bound: no frame, and the next page begins below
        // the last one looked at (frame total − MAX_EXAMINED + 1).
        let first = index.page(None, 10, open);
        assert!(first.frames.is_empty());
        let stopped = total - MAX_EXAMINED as u64 + 1;
        assert_eq!(
            first.next.as_deref(),
            Some(format!("frame-{stopped:06}").as_str())
        );
        let second = index.page(Some(stopped), 10, open);
        assert_eq!(ids(&second), ["frame-000001"]);
        assert_eq!(second.next, None, "the oldest: the end");
        // Unfiltered: full pages, the next below the last listed.
        let all = index.page(None, 3, |_| true);
        assert_eq!(
            ids(&all),
            [total, total - 1, total - 2].map(|n| format!("frame-{n:06}"))
        );
        assert_eq!(all.next, Some(format!("frame-{:06}", total - 2)));
        // A page that ends exactly at the oldest frame has no next.
        let last = index.page(Some(3), 2, |_| true);
        assert_eq!(ids(&last), ["frame-000002", "frame-000001"]);
        assert_eq!(last.next, None);
    }
}
