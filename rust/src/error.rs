//! The one error type of the crate: a bad argument, named, with its value and what was expected.
//! The Python bindings raise it as `ValueError` with the same message.

use std::fmt;

#[derive(Clone, Debug, PartialEq)]
pub struct ArgError {
    pub argument: &'static str,
    pub message: String,
}

impl ArgError {
    pub fn new(argument: &'static str, message: impl Into<String>) -> Self {
        Self { argument, message: message.into() }
    }
}

impl fmt::Display for ArgError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.argument, self.message)
    }
}

impl std::error::Error for ArgError {}

pub type Result<T> = std::result::Result<T, ArgError>;
