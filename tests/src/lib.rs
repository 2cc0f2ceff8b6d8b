//! Cross-crate tests live in tests/.
pub mod stack;
