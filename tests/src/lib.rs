//! Cross-crate tests live in tests/.
pub mod monitor;
pub mod python;
pub mod stack;
