//! The package's exception and the conversions into it.

use pyo3::PyErr;

pyo3::create_exception!(
    ptpdata,
    PtpdataError,
    pyo3::exceptions::PyException,
    "An error of the ptpdata core: a store, cache or window spec that cannot be used, with the file, \
     feature and what was expected."
);

/// `PtpdataError(message)` (the libraries' errors name the file and what was expected).
pub fn err(e: impl std::fmt::Display) -> PyErr {
    PtpdataError::new_err(e.to_string())
}

/// [`err`] with a leading context, `"{context}: {e}"`.
pub fn err_ctx(context: impl std::fmt::Display, e: impl std::fmt::Display) -> PyErr {
    PtpdataError::new_err(format!("{context}: {e}"))
}

/// `ValueError(message)`.
pub fn value_err(msg: impl Into<String>) -> PyErr {
    pyo3::exceptions::PyValueError::new_err(msg.into())
}
