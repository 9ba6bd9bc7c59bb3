//! d2reg's errors as Python exceptions. The exception classes are defined in Python
//! (`d2reg/_errors.py`) so that they can subclass both `d2reg.Error` and the built-in exception
//! a Python user would catch (`ValueError`, `OSError`); they are looked up on first use.

use pyo3::import_exception;
use pyo3::PyErr;

import_exception!(d2reg._errors, Error);
import_exception!(d2reg._errors, ReadError);
import_exception!(d2reg._errors, WriteError);
import_exception!(d2reg._errors, InvalidInput);
import_exception!(d2reg._errors, GpuError);

/// The exception for a library error, with the library's message.
pub fn to_py(e: d2reg::Error) -> PyErr {
    use d2reg::Error as E;
    // The exception's class says "invalid input" already: the message without that prefix.
    let message = e.message();
    match e {
        E::Read(_) => ReadError::new_err(message),
        E::Write(_) => WriteError::new_err(message),
        E::Gpu(_) => GpuError::new_err(message),
        E::InvalidInput(_) | E::Degenerate(_) | E::GridTooLarge { .. } => {
            InvalidInput::new_err(message)
        }
        _ => Error::new_err(message),
    }
}

/// An [`InvalidInput`] with `message`.
pub fn invalid(message: impl Into<String>) -> PyErr {
    InvalidInput::new_err(message.into())
}

/// `Result<T, d2reg::Error>` to `PyResult<T>`.
pub trait IntoPy<T> {
    /// The value, or the matching Python exception.
    fn py(self) -> pyo3::PyResult<T>;
}

impl<T> IntoPy<T> for Result<T, d2reg::Error> {
    fn py(self) -> pyo3::PyResult<T> {
        self.map_err(to_py)
    }
}
