//! Standard output of `postfitctl`: JSON lines or human text, flushed per message so
//! a stream reads live through a pipe; a closed pipe ends the command quietly.

use std::io::Write;

use super::error::CtlError;
use super::json::{Json, ProtoName};

/// Where a command prints its results.
#[derive(Debug)]
pub struct Out {
    /// JSON lines instead of text.
    pub json: bool,
    /// The proto3 JSON printer.
    printer: Json,
}

impl Out {
    /// Output in JSON (`json`) or text.
    pub fn new(json: bool) -> Self {
        Self {
            json,
            printer: Json::new(),
        }
    }

    /// Prints `text` as is (a trailing newline is added when missing).
    ///
    /// # Errors
    /// [`CtlError::StdoutClosed`] on a closed pipe, [`CtlError::Io`] otherwise.
    pub fn text(&self, text: &str) -> Result<(), CtlError> {
        let mut stdout = std::io::stdout().lock();
        let result = if text.ends_with('\n') {
            stdout.write_all(text.as_bytes())
        } else {
            writeln!(stdout, "{text}")
        }
        .and_then(|()| stdout.flush());
        result.map_err(|e| {
            if e.kind() == std::io::ErrorKind::BrokenPipe {
                CtlError::StdoutClosed
            } else {
                CtlError::io("standard output", e)
            }
        })
    }

    /// Prints `message`: one JSON line, or `human(message)`.
    ///
    /// # Errors
    /// As [`Out::text`].
    pub fn message<M: ProtoName>(
        &self,
        message: &M,
        human: impl FnOnce(&M) -> String,
    ) -> Result<(), CtlError> {
        if self.json {
            self.text(&self.printer.line(message))
        } else {
            self.text(&human(message))
        }
    }

    /// The JSON printer.
    pub fn printer(&self) -> &Json {
        &self.printer
    }
}
