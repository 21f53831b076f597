//! An independent GSF reader written from the format's definition (Gwyddion Simple
//! Field): the oracle for the files the daemon writes. It shares no code with
//! `postfit_gsf`.

/// A GSF file as the oracle reads it.
pub struct OracleGsf {
    pub header: Vec<(String, String)>,
    /// NULs between the header text and the pixels.
    pub padding: usize,
    /// Length of the header text (magic line included), bytes.
    pub header_len: usize,
    pub data: Vec<f32>,
}

impl OracleGsf {
    pub fn value(&self, key: &str) -> &str {
        self.header
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
            .unwrap_or_else(|| panic!("header has no {key}"))
    }

    pub fn float(&self, key: &str) -> f64 {
        self.value(key).parse().expect("a float")
    }
}

/// Reads a GSF file straight from the format's definition.
pub fn oracle_read(bytes: &[u8]) -> OracleGsf {
    let magic = b"Gwyddion Simple Field 1.0\n";
    assert_eq!(&bytes[..magic.len()], magic, "magic line");
    let header_len = bytes
        .iter()
        .position(|&b| b == 0)
        .expect("NUL after header");
    let text = std::str::from_utf8(&bytes[magic.len()..header_len]).expect("text header");
    assert!(text.ends_with('\n'), "every header line ends in \\n");
    let header: Vec<(String, String)> = text
        .lines()
        .map(|line| {
            let (k, v) = line.split_once(" = ").expect("`Key = Value`");
            (k.to_owned(), v.to_owned())
        })
        .collect();
    let x: usize = header
        .iter()
        .find(|(k, _)| k == "XRes")
        .expect("XRes")
        .1
        .parse()
        .expect("int");
    let y: usize = header
        .iter()
        .find(|(k, _)| k == "YRes")
        .expect("YRes")
        .1
        .parse()
        .expect("int");

    // The pixel block is the last 4·x·y bytes; what lies between is the padding.
    let data_start = bytes
        .len()
        .checked_sub(4 * x * y)
        .expect("room for the pixels");
    let padding = data_start
        .checked_sub(header_len)
        .expect("pixels after the header");
    assert!((1..=4).contains(&padding), "{padding} NULs of padding");
    assert_eq!(
        (header_len + padding) % 4,
        0,
        "header + padding is a multiple of 4"
    );
    assert!(
        bytes[header_len..data_start].iter().all(|&b| b == 0),
        "padding is NULs"
    );

    let data = bytes[data_start..]
        .chunks(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect::<Vec<_>>();
    assert_eq!(data.len(), x * y, "XRes·YRes floats");
    OracleGsf {
        header,
        padding,
        header_len,
        data,
    }
}
