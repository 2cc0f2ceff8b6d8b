//! `se3 run`: the multi-process launcher (being written).
