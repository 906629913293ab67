//! InCloud's and CCL's memory, and LifelongPR's "random" selection: every environment learnt
//! gets an equal share of the bank, filled with random anchors and a random positive each
//! (what [`Selection`]'s defaults do).

use super::Selection;

pub struct Balanced;

impl Selection for Balanced {}
