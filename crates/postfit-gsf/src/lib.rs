//! Gwyddion Simple Field (`.gsf`): one channel of an image, written and read back.
//!
//! The format, as Gwyddion defines it:
//!
//! 1. the line `Gwyddion Simple Field 1.0`, then `Key = Value` lines, each ending in
//!    `\n`. `XRes` and `YRes` (pixels, integers > 0) are required; `XReal`, `YReal`
//!    (physical size), `XOffset`, `YOffset`, `XYUnits`, `ZUnits`, `Title` and any
//!    other key (free metadata) are optional;
//! 2. NUL bytes, at least one and at most four, so that the header including them is
//!    a multiple of 4 bytes long;
//! 3. `XRes·YRes` little-endian IEEE-754 32-bit floats, row by row. The first row is
//!    the top of the image as Gwyddion shows it; row index = scan line, column =
//!    pixel along the line.
//!
//! Conventions here: lengths are in metres (`XYUnits = m`), heights in the unit
//! named by `ZUnits` (`m` for topography). The writer validates everything before it
//! writes a byte, so a failed call leaves the writer untouched.

use std::fmt::Write as _;
use std::io::Write;

/// The first line of every GSF file, without its `\n`.
pub const MAGIC: &str = "Gwyddion Simple Field 1.0";

/// Keys the writer sets itself; [`GsfImage::extra`] may not use them.
const RESERVED_KEYS: [&str; 9] = [
    "XRes", "YRes", "XReal", "YReal", "XOffset", "YOffset", "XYUnits", "ZUnits", "Title",
];

/// One channel of an image, borrowed, ready to be written by [`write_gsf`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GsfImage<'a> {
    /// Pixels per line (columns), > 0.
    pub x_res: usize,
    /// Lines (rows), > 0.
    pub y_res: usize,
    /// Width of the image, m; finite and > 0 (Gwyddion needs a positive size).
    pub x_real_m: f64,
    /// Height of the image, m; finite and > 0.
    pub y_real_m: f64,
    /// Position of the left edge, m; finite.
    pub x_offset_m: f64,
    /// Position of the top edge, m; finite.
    pub y_offset_m: f64,
    /// Unit of the pixel values (`m` for topography); omitted from the file when empty.
    pub z_units: &'a str,
    /// Channel title shown by Gwyddion; omitted from the file when empty.
    pub title: &'a str,
    /// Free metadata, written as `key = value` lines after the standard keys, in order.
    pub extra: &'a [(String, String)],
    /// Pixel values, row-major (`data_m[row * x_res + column]`), `x_res·y_res` of them,
    /// in `z_units`; each must be finite as a 32-bit float.
    pub data_m: &'a [f64],
}

/// A GSF file read back by [`read_gsf`].
#[derive(Debug, Clone, PartialEq)]
pub struct GsfData {
    /// Pixels per line (columns).
    pub x_res: usize,
    /// Lines (rows).
    pub y_res: usize,
    /// Every `key = value` line of the header, in file order, both sides trimmed
    /// (`XRes` and `YRes` included).
    pub header: Vec<(String, String)>,
    /// Pixel values, row-major, `x_res·y_res` of them.
    pub data: Vec<f32>,
}

impl GsfData {
    /// Returns the value of the first header line with key `key`, if there is one.
    pub fn value(&self, key: &str) -> Option<&str> {
        self.header
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }
}

/// An image that cannot be written, or bytes that are not a GSF file.
#[derive(Debug, thiserror::Error)]
pub enum GsfError {
    /// `data_m` does not hold `x_res·y_res` values.
    #[error("image is {x_res}×{y_res} pixels but {got} values were given")]
    DataLength {
        /// Pixels per line.
        x_res: usize,
        /// Lines.
        y_res: usize,
        /// Values given.
        got: usize,
    },
    /// A pixel is NaN, infinite, or too large for a 32-bit float.
    #[error("pixel at row {row}, column {column} is {value}, not a finite 32-bit float")]
    NonFinite {
        /// Row (line) of the pixel.
        row: usize,
        /// Column of the pixel.
        column: usize,
        /// The offending value.
        value: f64,
    },
    /// A header key or value cannot be written (or, when reading, makes no sense).
    #[error("GSF header `{key}`: {reason}")]
    BadHeader {
        /// The key concerned.
        key: String,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// The bytes do not start with the GSF magic line.
    #[error("not a Gwyddion Simple Field file: it does not start with `{MAGIC}`")]
    NotGsf,
    /// The header is not terminated or padded as the format requires.
    #[error("malformed GSF header: {0}")]
    Malformed(&'static str),
    /// The pixel block is not `4·XRes·YRes` bytes long.
    #[error(
        "GSF pixel block is {got} bytes, XRes·YRes needs {expected}: the file is truncated or corrupt"
    )]
    PixelBytes {
        /// Bytes that `XRes·YRes` floats take.
        expected: usize,
        /// Bytes found after the header.
        got: usize,
    },
    /// The writer failed.
    #[error("cannot write GSF data: {0}")]
    Io(#[from] std::io::Error),
    /// The reader failed.
    #[error("cannot read GSF data: {0}")]
    Read(std::io::Error),
}

/// Writes `image` as a GSF file to `w`, with `XYUnits = m`.
///
/// Everything is validated and encoded in memory first, then written with one
/// `write_all`; the caller flushes and syncs.
///
/// # Errors
///
/// [`GsfError::DataLength`] if `data_m` is not `x_res·y_res` long,
/// [`GsfError::NonFinite`] for a pixel that is not a finite `f32`,
/// [`GsfError::BadHeader`] for a zero resolution, a non-finite or non-positive size, a
/// non-finite offset, a value holding a newline, CR or NUL or starting or ending with
/// whitespace (readers would drop it), or an extra key that is
/// empty, reserved, padded with spaces or holds `=`; [`GsfError::Io`] if `w` fails.
/// Nothing is written when validation fails.
pub fn write_gsf(w: &mut impl Write, image: &GsfImage) -> Result<(), GsfError> {
    let bytes = encode(image)?;
    w.write_all(&bytes)?;
    Ok(())
}

/// Encodes `image` as the bytes of a GSF file (see [`write_gsf`]).
///
/// # Errors
///
/// As [`write_gsf`], without [`GsfError::Io`].
pub fn encode(image: &GsfImage) -> Result<Vec<u8>, GsfError> {
    let header = header_text(image)?;
    let pixels = image
        .x_res
        .checked_mul(image.y_res)
        .filter(|&n| n == image.data_m.len())
        .ok_or(GsfError::DataLength {
            x_res: image.x_res,
            y_res: image.y_res,
            got: image.data_m.len(),
        })?;

    let padding = padding_len(header.len());
    let mut bytes = Vec::with_capacity(header.len() + padding + 4 * pixels);
    bytes.extend_from_slice(header.as_bytes());
    bytes.resize(header.len() + padding, 0);
    for (index, &value) in image.data_m.iter().enumerate() {
        // Narrowing to f32 is the format's precision; values beyond f32 range become
        // infinite, which the check below refuses.
        let narrow = value as f32;
        if !narrow.is_finite() {
            return Err(GsfError::NonFinite {
                row: index / image.x_res,
                column: index % image.x_res,
                value,
            });
        }
        bytes.extend_from_slice(&narrow.to_le_bytes());
    }
    Ok(bytes)
}

/// Number of NULs after a header of `header_len` bytes: 1..=4, making the total a
/// multiple of 4.
fn padding_len(header_len: usize) -> usize {
    4 - header_len % 4
}

/// The header text of `image`, magic line included, every line ending in `\n`.
fn header_text(image: &GsfImage) -> Result<String, GsfError> {
    for (key, res) in [("XRes", image.x_res), ("YRes", image.y_res)] {
        if res == 0 {
            return Err(bad(key, "resolution must be at least 1 pixel"));
        }
    }
    for (key, size) in [("XReal", image.x_real_m), ("YReal", image.y_real_m)] {
        if !(size.is_finite() && size > 0.0) {
            return Err(bad(key, "physical size must be a finite number > 0 m"));
        }
    }
    for (key, offset) in [("XOffset", image.x_offset_m), ("YOffset", image.y_offset_m)] {
        if !offset.is_finite() {
            return Err(bad(key, "offset must be a finite number of metres"));
        }
    }

    let mut text = format!("{MAGIC}\n");
    let mut line = |key: &str, value: &dyn std::fmt::Display| {
        // Writing into a String cannot fail.
        let _ = writeln!(text, "{key} = {value}");
    };
    line("XRes", &image.x_res);
    line("YRes", &image.y_res);
    // `Display` for f64 is the shortest text that parses back to the same value.
    line("XReal", &image.x_real_m);
    line("YReal", &image.y_real_m);
    line("XOffset", &image.x_offset_m);
    line("YOffset", &image.y_offset_m);
    line("XYUnits", &"m");
    if !image.z_units.is_empty() {
        check_value("ZUnits", image.z_units)?;
        line("ZUnits", &image.z_units);
    }
    if !image.title.is_empty() {
        check_value("Title", image.title)?;
        line("Title", &image.title);
    }
    for (key, value) in image.extra {
        check_key(key)?;
        check_value(key, value)?;
        line(key, value);
    }
    Ok(text)
}

/// A [`GsfError::BadHeader`] for `key`.
fn bad(key: &str, reason: &'static str) -> GsfError {
    GsfError::BadHeader {
        key: key.to_owned(),
        reason,
    }
}

/// Refuses an extra key Gwyddion would misread.
fn check_key(key: &str) -> Result<(), GsfError> {
    if key.is_empty() {
        return Err(bad(key, "key is empty"));
    }
    if key.contains(['\n', '\r', '\0', '=']) {
        return Err(bad(key, "key holds a newline, CR, NUL or `=`"));
    }
    if key.trim() != key {
        return Err(bad(key, "key starts or ends with whitespace"));
    }
    if RESERVED_KEYS.contains(&key) {
        return Err(bad(key, "key is set by the writer itself"));
    }
    Ok(())
}

/// Refuses a value that would not read back as written: a newline, CR or NUL breaks
/// the line structure of the header, and readers ignore whitespace at either end of a
/// value (GSF definition).
fn check_value(key: &str, value: &str) -> Result<(), GsfError> {
    if value.contains(['\n', '\r', '\0']) {
        return Err(bad(key, "value holds a newline, CR or NUL"));
    }
    if value.trim() != value {
        return Err(bad(
            key,
            "value starts or ends with whitespace, which readers drop",
        ));
    }
    Ok(())
}

/// Where the pixels of a GSF file are, from its header: what [`check_gsf`] found in a
/// file whose every pixel it read and checked, and what [`read_row`] reads rows by.
#[derive(Debug, Clone, PartialEq)]
pub struct GsfLayout {
    /// Pixels per line (columns).
    pub x_res: usize,
    /// Lines (rows).
    pub y_res: usize,
    /// Every `key = value` line of the header, as in [`GsfData::header`].
    pub header: Vec<(String, String)>,
    /// The offset of the first pixel: the header and its padding.
    pub data_start: u64,
}

impl GsfLayout {
    /// Bytes of the pixel block, `4·XRes·YRes`.
    pub fn data_len(&self) -> u64 {
        (self.x_res * self.y_res * 4) as u64
    }
}

/// The longest header [`check_gsf`] reads; a longer one is refused as malformed. The
/// writer's headers are a few hundred bytes.
pub const MAX_HEADER_BYTES: usize = 1 << 20;

/// Reads a GSF file from its bytes.
///
/// Lenient where Gwyddion is (blank header lines, spaces around `=`), strict where a
/// truncated or corrupt file would otherwise pass: the padding must be 1..=4 NULs to
/// a multiple of 4, and the pixel block exactly `4·XRes·YRes` bytes of finite floats.
///
/// # Errors
///
/// [`GsfError::NotGsf`] without the magic line, [`GsfError::Malformed`] for a header
/// that is not terminated, not padded, not UTF-8 or has a line without `=`,
/// [`GsfError::BadHeader`] for a missing or invalid `XRes`/`YRes`,
/// [`GsfError::PixelBytes`] for a pixel block of the wrong size, and
/// [`GsfError::NonFinite`] for a NaN or infinite pixel.
pub fn read_gsf(bytes: &[u8]) -> Result<GsfData, GsfError> {
    let layout = parse_header(bytes)?;
    let (x_res, expected) = (layout.x_res, layout.data_len() as usize);
    let block = &bytes[layout.data_start as usize..];
    if block.len() != expected {
        return Err(GsfError::PixelBytes {
            expected,
            got: block.len(),
        });
    }
    let mut data = Vec::with_capacity(expected / 4);
    for (index, chunk) in block.chunks_exact(4).enumerate() {
        data.push(pixel(chunk, index, x_res)?);
    }
    Ok(GsfData {
        x_res,
        y_res: layout.y_res,
        header: layout.header,
        data,
    })
}

/// Checks a GSF file read from `r` exactly as [`read_gsf`] checks its bytes, with the
/// same errors, holding only its header and one chunk of pixels at a time: the check
/// of a file of any size before it is streamed.
///
/// # Errors
///
/// As [`read_gsf`]; [`GsfError::Malformed`] for a header longer than
/// [`MAX_HEADER_BYTES`], [`GsfError::Read`] if `r` fails.
pub fn check_gsf(r: &mut impl std::io::Read) -> Result<GsfLayout, GsfError> {
    const CHUNK: usize = 64 * 1024;
    let mut buf = Vec::with_capacity(4096);
    let mut chunk = vec![0u8; CHUNK];
    // The header, its NUL and its padding (at most 4 bytes after the NUL), refused
    // as soon as it cannot be one: no magic line (as read_gsf refuses it first), or
    // no NUL within MAX_HEADER_BYTES.
    let magic = format!("{MAGIC}\n");
    let mut eof = false;
    let mut nul: Option<usize> = None;
    // Bytes of `buf` already searched for the NUL: each byte is looked at once.
    let mut searched = 0;
    loop {
        if nul.is_none() {
            nul = buf[searched..]
                .iter()
                .position(|&b| b == 0)
                .map(|p| p + searched);
            searched = buf.len();
        }
        let prefix = buf.len().min(magic.len());
        if buf[..prefix] != magic.as_bytes()[..prefix] {
            return Err(GsfError::NotGsf);
        }
        if nul.map_or(buf.len(), |n| n) > MAX_HEADER_BYTES {
            return Err(GsfError::Malformed("header longer than 1 MiB"));
        }
        if nul.is_some_and(|n| buf.len() >= n + padding_len(n)) || eof {
            break;
        }
        let n = read_some(r, &mut chunk)?;
        eof = n == 0;
        buf.extend_from_slice(&chunk[..n]);
    }
    let layout = parse_header(&buf)?;
    let expected = layout.data_len() as usize;
    // The pixels: counted to the end (a wrong length is the error to report first, as
    // read_gsf reports it), each one checked on the way.
    let mut got = 0usize;
    let mut first_bad: Option<GsfError> = None;
    let mut carry: Vec<u8> = buf.split_off(layout.data_start as usize);
    drop(buf);
    loop {
        let whole = carry.len() / 4 * 4;
        for (i, bytes) in carry[..whole].chunks_exact(4).enumerate() {
            if first_bad.is_none()
                && let Err(e) = pixel(bytes, got / 4 + i, layout.x_res)
            {
                first_bad = Some(e);
            }
        }
        got += whole;
        carry.drain(..whole);
        let n = read_some(r, &mut chunk)?;
        if n == 0 {
            got += carry.len();
            break;
        }
        carry.extend_from_slice(&chunk[..n]);
    }
    if got != expected {
        return Err(GsfError::PixelBytes { expected, got });
    }
    match first_bad {
        Some(e) => Err(e),
        None => Ok(layout),
    }
}

/// Row `row` of a GSF file laid out as `layout` (from [`check_gsf`]), read from `r`.
///
/// # Errors
///
/// [`GsfError::BadHeader`] for a row past `YRes`, [`GsfError::Malformed`] if the file
/// ends inside the row, [`GsfError::NonFinite`] for a NaN or infinite pixel (the file
/// changed since it was checked), [`GsfError::Read`] if `r` fails.
pub fn read_row(
    r: &mut (impl std::io::Read + std::io::Seek),
    layout: &GsfLayout,
    row: usize,
) -> Result<Vec<f32>, GsfError> {
    if row >= layout.y_res {
        return Err(bad("YRes", "row past the last line"));
    }
    let row_bytes = layout.x_res * 4;
    r.seek(std::io::SeekFrom::Start(
        layout.data_start + (row * row_bytes) as u64,
    ))
    .map_err(GsfError::Read)?;
    let mut bytes = vec![0u8; row_bytes];
    r.read_exact(&mut bytes).map_err(|e| match e.kind() {
        std::io::ErrorKind::UnexpectedEof => {
            GsfError::Malformed("the file ends inside a line: it is shorter than its header says")
        }
        _ => GsfError::Read(e),
    })?;
    bytes
        .chunks_exact(4)
        .enumerate()
        .map(|(i, b)| pixel(b, row * layout.x_res + i, layout.x_res))
        .collect()
}

/// Reads into `buf`, retrying on an interruption; 0 at the end.
fn read_some(r: &mut impl std::io::Read, buf: &mut [u8]) -> Result<usize, GsfError> {
    loop {
        match r.read(buf) {
            Ok(n) => return Ok(n),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(GsfError::Read(e)),
        }
    }
}

/// Pixel number `index` from its 4 little-endian bytes, if finite.
fn pixel(bytes: &[u8], index: usize, x_res: usize) -> Result<f32, GsfError> {
    let value = f32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]);
    if value.is_finite() {
        Ok(value)
    } else {
        Err(GsfError::NonFinite {
            row: index / x_res,
            column: index % x_res,
            value: f64::from(value),
        })
    }
}

/// The header of a GSF file from its first bytes (at least the header and its
/// padding): everything [`read_gsf`] checks but the pixels.
fn parse_header(bytes: &[u8]) -> Result<GsfLayout, GsfError> {
    let magic_line = format!("{MAGIC}\n");
    if !bytes.starts_with(magic_line.as_bytes()) {
        return Err(GsfError::NotGsf);
    }
    let header_len = bytes
        .iter()
        .position(|&b| b == 0)
        .ok_or(GsfError::Malformed("no NUL byte ends the header"))?;
    let data_start = header_len + padding_len(header_len);
    let padding = bytes
        .get(header_len..data_start)
        .ok_or(GsfError::Malformed("file ends inside the header padding"))?;
    if padding.iter().any(|&b| b != 0) {
        return Err(GsfError::Malformed(
            "header is not padded with NULs to a multiple of 4 bytes",
        ));
    }
    let text = std::str::from_utf8(&bytes[magic_line.len()..header_len])
        .map_err(|_| GsfError::Malformed("header is not UTF-8 text"))?;
    if !text.is_empty() && !text.ends_with('\n') {
        return Err(GsfError::Malformed(
            "last header line does not end in a newline",
        ));
    }

    let mut header = Vec::new();
    for raw in text.lines() {
        if raw.trim().is_empty() {
            continue;
        }
        let (key, value) = raw
            .split_once('=')
            .ok_or(GsfError::Malformed("a header line has no `=`"))?;
        header.push((key.trim().to_owned(), value.trim().to_owned()));
    }
    let resolution = |key: &str| -> Result<usize, GsfError> {
        let value = header
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v)
            .ok_or_else(|| bad(key, "required key is missing"))?;
        match value.parse::<usize>() {
            Ok(n) if n > 0 => Ok(n),
            _ => Err(bad(key, "resolution is not an integer >= 1")),
        }
    };
    let x_res = resolution("XRes")?;
    let y_res = resolution("YRes")?;
    x_res
        .checked_mul(y_res)
        .and_then(|n| n.checked_mul(4))
        .ok_or_else(|| bad("XRes", "XRes·YRes overflows"))?;
    Ok(GsfLayout {
        x_res,
        y_res,
        header,
        data_start: data_start as u64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image<'a>(data: &'a [f64], extra: &'a [(String, String)], title: &'a str) -> GsfImage<'a> {
        GsfImage {
            x_res: 3,
            y_res: 2,
            x_real_m: 1e-5,
            y_real_m: 5e-6,
            x_offset_m: 0.0,
            y_offset_m: -2.5e-7,
            z_units: "m",
            title,
            extra,
            data_m: data,
        }
    }

    const DATA: [f64; 6] = [0.0, 1e-9, -2e-9, 3.5e-9, 1.0, -0.25];

    /// Splits encoded bytes into (header text length, NUL count), independently of
    /// the reader.
    fn header_and_padding(bytes: &[u8]) -> (usize, usize) {
        let header = bytes.iter().position(|&b| b == 0).expect("a NUL");
        let nuls = bytes[header..].iter().take_while(|&&b| b == 0).count();
        (header, nuls)
    }

    #[test]
    fn padding_rule_holds_for_every_header_length_mod_4() {
        // Titles of growing length shift the header length through all residues
        // mod 4; the pixel block starts with a non-zero byte so the NUL count is exact.
        let data = [1.1; 6];
        assert_ne!((1.1f32).to_le_bytes()[0], 0);
        let mut residues = std::collections::BTreeSet::new();
        for n in 0..12 {
            let title = "t".repeat(n + 1);
            let bytes = encode(&image(&data, &[], &title)).expect("valid image");
            let (header, nuls) = header_and_padding(&bytes);
            assert!((1..=4).contains(&nuls), "{nuls} NULs after {header} bytes");
            assert_eq!((header + nuls) % 4, 0);
            assert_eq!(bytes.len(), header + nuls + 4 * 6);
            residues.insert(header % 4);
        }
        assert_eq!(residues.len(), 4, "all four residues were exercised");
    }

    #[test]
    fn padding_len_is_one_to_four() {
        assert_eq!(padding_len(0), 4);
        assert_eq!(padding_len(1), 3);
        assert_eq!(padding_len(2), 2);
        assert_eq!(padding_len(3), 1);
        assert_eq!(padding_len(4), 4);
        assert_eq!(padding_len(103), 1);
    }

    #[test]
    fn header_starts_with_magic_and_lists_the_keys() {
        let extra = [("Prescan".to_owned(), "frame-000001".to_owned())];
        let bytes = encode(&image(&DATA, &extra, "Trace")).expect("valid image");
        let (header, _) = header_and_padding(&bytes);
        let text = std::str::from_utf8(&bytes[..header]).expect("ASCII");
        assert_eq!(
            text,
            "Gwyddion Simple Field 1.0\nXRes = 3\nYRes = 2\nXReal = 0.00001\n\
             YReal = 0.000005\nXOffset = 0\nYOffset = -0.00000025\nXYUnits = m\n\
             ZUnits = m\nTitle = Trace\nPrescan = frame-000001\n"
        );
    }

    #[test]
    fn round_trip_through_the_reader() {
        let extra = [("Line rate".to_owned(), "10 Hz".to_owned())];
        let bytes = encode(&image(&DATA, &extra, "")).expect("valid image");
        let read = read_gsf(&bytes).expect("readable");
        assert_eq!((read.x_res, read.y_res), (3, 2));
        let want: Vec<f32> = DATA.iter().map(|&v| v as f32).collect();
        assert_eq!(read.data, want);
        assert_eq!(read.value("XReal"), Some("0.00001"));
        assert_eq!(read.value("Line rate"), Some("10 Hz"));
        assert_eq!(read.value("Title"), None, "an empty title is omitted");
    }

    #[test]
    fn write_gsf_writes_exactly_the_encoding() {
        let mut out = Vec::new();
        write_gsf(&mut out, &image(&DATA, &[], "x")).expect("valid image");
        assert_eq!(out, encode(&image(&DATA, &[], "x")).expect("valid image"));
    }

    #[test]
    fn wrong_data_length_is_refused() {
        let err = encode(&image(&DATA[..5], &[], "")).expect_err("5 of 6 values");
        assert!(matches!(
            err,
            GsfError::DataLength {
                x_res: 3,
                y_res: 2,
                got: 5
            }
        ));
    }

    #[test]
    fn non_finite_pixels_are_refused_with_their_position() {
        for bad_value in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300] {
            let mut data = DATA;
            data[4] = bad_value;
            let mut out = Vec::new();
            let err = write_gsf(&mut out, &image(&data, &[], "")).expect_err("non-finite");
            assert!(
                matches!(
                    err,
                    GsfError::NonFinite {
                        row: 1,
                        column: 1,
                        ..
                    }
                ),
                "{err}"
            );
            assert!(out.is_empty(), "nothing is written on error");
        }
    }

    #[test]
    fn bad_header_values_are_refused() {
        let cases: Vec<(Vec<(String, String)>, &str)> = vec![
            (vec![("Note".into(), "two\nlines".into())], "Note"),
            (vec![("Note".into(), "nul\0".into())], "Note"),
            (vec![("Note".into(), "cr\r".into())], "Note"),
            (vec![("Note".into(), " padded".into())], "Note"),
            (vec![("Note".into(), "padded\t".into())], "Note"),
            (vec![("".into(), "v".into())], ""),
            (vec![("a=b".into(), "v".into())], "a=b"),
            (vec![(" pad".into(), "v".into())], " pad"),
            (vec![("XRes".into(), "7".into())], "XRes"),
        ];
        for (extra, key) in &cases {
            let err = encode(&image(&DATA, extra, "")).expect_err("bad header");
            assert!(
                matches!(&err, GsfError::BadHeader { key: k, .. } if k == key),
                "{extra:?}: {err}"
            );
        }
        let err = encode(&image(&DATA, &[], "a\nb")).expect_err("bad title");
        assert!(matches!(err, GsfError::BadHeader { key, .. } if key == "Title"));

        let mut zero = image(&[], &[], "");
        zero.x_res = 0;
        assert!(matches!(encode(&zero), Err(GsfError::BadHeader { key, .. }) if key == "XRes"));
        let mut size = image(&DATA, &[], "");
        size.y_real_m = f64::NAN;
        assert!(matches!(encode(&size), Err(GsfError::BadHeader { key, .. }) if key == "YReal"));
        size.y_real_m = 0.0;
        assert!(matches!(encode(&size), Err(GsfError::BadHeader { key, .. }) if key == "YReal"));
        let mut offset = image(&DATA, &[], "");
        offset.x_offset_m = f64::INFINITY;
        assert!(
            matches!(encode(&offset), Err(GsfError::BadHeader { key, .. }) if key == "XOffset")
        );
    }

    #[test]
    fn io_errors_are_reported() {
        struct Broken;
        impl Write for Broken {
            fn write(&mut self, _: &[u8]) -> std::io::Result<usize> {
                Err(std::io::Error::other("disk on fire"))
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let err = write_gsf(&mut Broken, &image(&DATA, &[], "")).expect_err("broken writer");
        assert!(matches!(err, GsfError::Io(_)));
        assert!(err.to_string().contains("disk on fire"));
    }

    #[test]
    fn reader_refuses_damaged_files() {
        let good = encode(&image(&DATA, &[], "")).expect("valid image");
        assert!(matches!(read_gsf(b"P5\n3 2\n"), Err(GsfError::NotGsf)));
        assert!(matches!(
            read_gsf(&good[..good.len() - 1]),
            Err(GsfError::PixelBytes {
                expected: 24,
                got: 23
            })
        ));
        let mut longer = good.clone();
        longer.push(0);
        assert!(matches!(
            read_gsf(&longer),
            Err(GsfError::PixelBytes { .. })
        ));
        let (header, _) = header_and_padding(&good);
        assert!(matches!(
            read_gsf(&good[..header]),
            Err(GsfError::Malformed(_))
        ));
        let no_yres = b"Gwyddion Simple Field 1.0\nXRes = 1\n\0\0\0\0\0\0\0\0";
        assert!(matches!(
            read_gsf(no_yres),
            Err(GsfError::BadHeader { key, .. }) if key == "YRes"
        ));
        let mut nan = good.clone();
        let last = nan.len() - 4;
        nan[last..].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(matches!(
            read_gsf(&nan),
            Err(GsfError::NonFinite {
                row: 1,
                column: 2,
                ..
            })
        ));
    }

    /// A reader that hands out at most `step` bytes a call: chunk boundaries anywhere.
    struct Trickle<'a> {
        bytes: &'a [u8],
        step: usize,
    }

    impl std::io::Read for Trickle<'_> {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            let n = self.step.min(buf.len()).min(self.bytes.len());
            buf[..n].copy_from_slice(&self.bytes[..n]);
            self.bytes = &self.bytes[n..];
            Ok(n)
        }
    }

    /// The streaming check against the whole-file reader, as the oracle: the same
    /// answer (the layout, or the same error) for every damaged variant of a file,
    /// read in chunks of every awkward size.
    #[test]
    fn the_streaming_check_agrees_with_the_reader_on_every_damage() {
        // Not starting at 0.0: the padding's NULs are counted up to the first pixel.
        let data: Vec<f64> = (1..=40 * 7).map(|i| f64::from(i) * 1e-9).collect();
        let mut img = image(&data, &[], "Trace");
        img.x_res = 40;
        img.y_res = 7;
        let good = encode(&img).expect("valid image");
        let (header, nuls) = header_and_padding(&good);
        let mut variants: Vec<Vec<u8>> = vec![good.clone(), Vec::new(), b"P5\n".to_vec()];
        for cut in [
            1,
            header - 1,
            header,
            header + nuls - 1,
            header + nuls + 5,
            good.len() - 1,
        ] {
            variants.push(good[..cut].to_vec());
        }
        let mut longer = good.clone();
        longer.extend_from_slice(&[0; 9]);
        variants.push(longer);
        for (at, value) in [
            (0usize, f32::NAN),
            (40 * 3 + 17, f32::INFINITY),
            (279, f32::NEG_INFINITY),
        ] {
            let mut bad = good.clone();
            let i = header + nuls + 4 * at;
            bad[i..i + 4].copy_from_slice(&value.to_le_bytes());
            variants.push(bad.clone());
            bad.pop();
            variants.push(bad); // non-finite and short: the length is reported
        }
        let mut no_nul = good[..header].to_vec();
        no_nul.extend_from_slice(b"more");
        variants.push(no_nul);
        // A padding byte that is not NUL.
        let mut padded = good.clone();
        if nuls > 1 {
            padded[header + 1] = b'x';
            variants.push(padded);
        }
        // Two bad pixels: the first is the one reported.
        let mut two = good.clone();
        for at in [100, 7] {
            let i = header + nuls + 4 * at;
            two[i..i + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        }
        variants.push(two);
        // A large file that is not GSF at all, with no NUL: not GSF, whatever its size.
        variants.push(vec![b'a'; MAX_HEADER_BYTES + 10]);
        for bytes in &variants {
            let whole = read_gsf(bytes);
            for step in [1, 3, 4, 7, 64, 1 << 20] {
                let streamed = check_gsf(&mut Trickle { bytes, step });
                match (&whole, &streamed) {
                    (Ok(w), Ok(s)) => {
                        assert_eq!((s.x_res, s.y_res, &s.header), (w.x_res, w.y_res, &w.header));
                        assert_eq!(s.data_start as usize + 4 * w.data.len(), bytes.len());
                    }
                    (Err(w), Err(s)) => assert_eq!(s.to_string(), w.to_string(), "step {step}"),
                    _ => panic!("read_gsf {whole:?} but check_gsf {streamed:?} (step {step})"),
                }
            }
        }
    }

    #[test]
    fn a_header_without_end_is_refused_after_a_mebibyte() {
        let mut bytes = format!("{MAGIC}\n").into_bytes();
        bytes.resize(MAX_HEADER_BYTES + 100_000, b'x');
        let err = check_gsf(&mut Trickle {
            bytes: &bytes,
            step: 4096,
        })
        .unwrap_err();
        assert!(
            matches!(err, GsfError::Malformed(m) if m.contains("1 MiB")),
            "{err}"
        );
    }

    #[test]
    fn rows_read_back_as_the_whole_image_has_them() {
        let data: Vec<f64> = (0..5 * 4).map(|i| f64::from(i) * 0.5 - 3.0).collect();
        let mut img = image(&data, &[], "Retrace");
        img.x_res = 5;
        img.y_res = 4;
        let bytes = encode(&img).expect("valid image");
        let whole = read_gsf(&bytes).expect("reads");
        let mut file = std::io::Cursor::new(bytes.clone());
        let layout = check_gsf(&mut file).expect("checks");
        for row in [2, 0, 3, 1] {
            let got = read_row(&mut file, &layout, row).expect("row");
            assert_eq!(got, whole.data[row * 5..(row + 1) * 5]);
        }
        assert!(matches!(
            read_row(&mut file, &layout, 4),
            Err(GsfError::BadHeader { .. })
        ));
        // The file shortened after its check: the row inside the cut is an error.
        let mut short = std::io::Cursor::new(bytes[..bytes.len() - 3].to_vec());
        assert!(matches!(
            read_row(&mut short, &layout, 3),
            Err(GsfError::Malformed(m)) if m.contains("inside a line")
        ));
        assert_eq!(
            read_row(&mut short, &layout, 2).expect("row 2"),
            whole.data[10..15]
        );
    }
}
