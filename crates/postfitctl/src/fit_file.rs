//! The FIT.json of `postfitctl fit set --file`: `{"forward":[c0,..],"backward":[..]}`,
//! or the Fit that `postfitctl fit get --json` prints (`{"forward":{"coefficients":
//! [..]},..}`, other fields ignored), so that get → edit → set round-trips.
//!
//! Only the shape is checked here; the daemon checks the coefficients (count, drive
//! limits) and answers INVALID_ARGUMENT naming the field.

use serde_json::Value;

/// The coefficients of a fit file, volts, `c_0` first.
#[derive(Debug, Clone, PartialEq)]
pub struct FitFile {
    /// The trace half.
    pub forward: Vec<f64>,
    /// The retrace half.
    pub backward: Vec<f64>,
}

/// Reads a fit file's text.
///
/// # Errors
/// A message for a person when the text is not JSON, or `forward`/`backward` are
/// missing or not lists of numbers (bare or under `coefficients`).
pub fn parse(text: &str) -> Result<FitFile, String> {
    let value: Value = serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
    let object = value
        .as_object()
        .ok_or("expected a JSON object with `forward` and `backward`")?;
    let half = |name: &str| -> Result<Vec<f64>, String> {
        let v = object
            .get(name)
            .ok_or_else(|| format!("`{name}` is missing"))?;
        let list = match v {
            Value::Array(list) => list,
            Value::Object(o) => match o.get("coefficients") {
                Some(Value::Array(list)) => list,
                _ => return Err(format!("`{name}.coefficients` is not a list of numbers")),
            },
            _ => {
                return Err(format!(
                    "`{name}` is neither a list of numbers nor {{\"coefficients\": [..]}}"
                ));
            }
        };
        list.iter()
            .enumerate()
            .map(|(i, c)| {
                c.as_f64()
                    .ok_or_else(|| format!("`{name}[{i}]` is {c}, not a number"))
            })
            .collect()
    };
    Ok(FitFile {
        forward: half("forward")?,
        backward: half("backward")?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_shapes_are_read() {
        let plain = parse(r#"{"forward":[1,2.5,-3],"backward":[4,5,6e-1]}"#).unwrap();
        assert_eq!(plain.forward, vec![1.0, 2.5, -3.0]);
        assert_eq!(plain.backward, vec![4.0, 5.0, 0.6]);
        let from_get = parse(
            r#"{"forward":{"coefficients":[1,2,3]},"backward":{"coefficients":[4,5,6]},
                "order":2,"source":"FIT_SOURCE_PRESCAN","locked":false}"#,
        )
        .unwrap();
        assert_eq!(from_get.forward, vec![1.0, 2.0, 3.0]);
        assert_eq!(from_get.backward, vec![4.0, 5.0, 6.0]);
    }

    #[test]
    fn bad_shapes_are_named() {
        assert!(parse("[1,2]").unwrap_err().contains("object"));
        assert!(
            parse(r#"{"forward":[1]}"#)
                .unwrap_err()
                .contains("`backward`")
        );
        assert!(
            parse(r#"{"forward":[1,"x"],"backward":[1]}"#)
                .unwrap_err()
                .contains("`forward[1]`")
        );
        assert!(parse("{").unwrap_err().starts_with("not JSON"));
    }
}
