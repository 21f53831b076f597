//! Acquisition output: frames on disk (DESIGN §5).
//!
//! A frame is one image: a Gwyddion Simple Field file per channel (trace and retrace
//! topography, lengths and heights in metres) and a JSON metadata file (settings, fit
//! used, prescan id, timings, metrics), stored crash-safely by [`FrameStore`]. The
//! same store keeps small state that must survive a restart, such as the last good
//! fit.
//!
//! | module | owns |
//! |---|---|
//! | [`binning`] | a scan line's samples into trace and retrace pixels (pure) |
//! | [`gsf`] | the GSF format (the `postfit-gsf` crate): writer and reader, no file system |
//! | [`store`] | the frame directory layout, atomic writes, listing, state files |

pub mod binning;
pub mod store;

pub use binning::LineBinning;
pub use postfit_gsf as gsf;
pub use postfit_gsf::{GsfData, GsfError, GsfImage, read_gsf, write_gsf};
pub use store::{FrameFiles, FrameStore, StorageSettings, StoreError};
