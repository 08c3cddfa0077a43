//! How the server tells an error: the whole cause chain on one line, and what a caught panic said.

use std::any::Any;
use std::error::Error;

/// `err` and each of its sources, joined by `": "`. A source whose text its parent already shows
/// (an error that both prints and returns its cause) is not repeated.
pub fn chain(err: &(dyn Error + 'static)) -> String {
    let mut text = err.to_string();
    let mut cause = err.source();
    while let Some(source) = cause {
        let line = source.to_string();
        if !text.contains(&line) {
            text.push_str(": ");
            text.push_str(&line);
        }
        cause = source.source();
    }
    text
}

/// The message of a panic caught with `catch_unwind`: the cause of a 500 `internal` or of a
/// model that failed to start.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct Panic(String);

impl Panic {
    /// The `&str` or `String` a panic carries; any other payload says so.
    pub fn from_payload(payload: &(dyn Any + Send)) -> Self {
        let message = payload
            .downcast_ref::<&str>()
            .map(|s| (*s).to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "a panic without a message".to_string());
        Panic(message)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    enum Outer {
        #[error("the step failed")]
        Step(#[source] Inner),
    }

    #[derive(Debug, thiserror::Error)]
    enum Inner {
        #[error("reading x.bin: {0}")]
        Io(#[source] std::io::Error),
    }

    #[test]
    fn the_chain_names_every_cause_once() {
        let err = Outer::Step(Inner::Io(std::io::Error::other("disk gone")));
        assert_eq!(chain(&err), "the step failed: reading x.bin: disk gone");
    }

    #[test]
    fn a_panic_keeps_its_message() {
        let caught = std::panic::catch_unwind(|| panic!("index {} out of range", 7)).unwrap_err();
        assert_eq!(
            Panic::from_payload(&*caught).to_string(),
            "index 7 out of range"
        );
        let caught = std::panic::catch_unwind(|| std::panic::panic_any(3u8)).unwrap_err();
        assert_eq!(
            Panic::from_payload(&*caught).to_string(),
            "a panic without a message"
        );
    }
}
