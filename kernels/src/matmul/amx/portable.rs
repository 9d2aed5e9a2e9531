//! Stand-ins for the tile code off x86-64, where AMX never exists: the API checks
//! availability first, so none of these is ever called.

use super::Matrix;
use crate::cpu::Isa;

pub(crate) fn detect() -> bool {
    false
}

pub(super) fn pack_panel(
    _isa: Isa,
    _w: &Matrix<'_>,
    _p: usize,
    _rows: &mut [u16],
    _panel: &mut [u16],
) {
}

/// # Safety
/// Never called: AMX is unavailable off x86-64.
pub(super) unsafe fn packed_panels(
    _w: &super::PackedWeights,
    _a: &[u16],
    _m: usize,
    _bias: Option<&[f32]>,
    _y: *mut f32,
    _panels: std::ops::Range<usize>,
) {
}

pub(super) fn pack_a(
    _isa: Isa,
    _x: &[f32],
    _m: usize,
    _k: usize,
    _a: &mut [u16],
    _blocks: std::ops::Range<usize>,
) {
}

/// # Safety
/// Never called: AMX is unavailable off x86-64.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn panels(
    _isa: Isa,
    _w: &Matrix<'_>,
    _a: &[u16],
    _m: usize,
    _bias: Option<&[f32]>,
    _y: *mut f32,
    _panels: std::ops::Range<usize>,
    _scratch: &mut [u16],
) {
}
