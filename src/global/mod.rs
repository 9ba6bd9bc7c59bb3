//! Global registration (placeholder while being written).
