//! Cross-crate tests live in tests/.
pub mod monitor;
pub mod stack;
