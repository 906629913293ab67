//! What ccl's own flex operations share ([`super::norm`]'s fused BatchNorm and
//! [`super::sparse::fused`]'s sparse convolution): the switch that sends them back to Burn's
//! composition, the test of whether a tensor may take them, and raw f32 buffers.

use burn::backend::flex::{FlexTensor, Layout};
use burn::backend::{Bytes, DispatchDevice};
use burn::tensor::{DType, Shape, Tensor};
use std::sync::atomic::{AtomicBool, Ordering};

/// Whether the fused operations are on (by default; `ccl bench --unfused` turns them off to
/// time Burn's composition in the same build).
static FUSED: AtomicBool = AtomicBool::new(true);

/// Turns the fused operations on or off for the whole process.
pub fn set_fused(enabled: bool) {
    FUSED.store(enabled, Ordering::Relaxed);
}

/// Whether the fused operations are on.
pub fn fused() -> bool {
    FUSED.load(Ordering::Relaxed)
}

/// Whether a fused operation serves `x`: the switch is on and `x` is a non-empty f32 tensor
/// on the flex backend (with or without autodiff).
pub fn serves<const D: usize>(x: &Tensor<D>) -> bool {
    fused()
        && x.shape().num_elements() > 0
        && x.dtype() == DType::F32
        && matches!(
            x.device().as_dispatch().clone().inner(),
            DispatchDevice::Flex(_)
        )
}

/// A contiguous tensor owning `values`. (`FlexTensor::empty` and `from_data` copy their bytes
/// again to enforce an alignment f32 does not need.)
pub fn owned(values: Vec<f32>, shape: Shape) -> FlexTensor {
    FlexTensor::new(
        Bytes::from_elems(values),
        Layout::contiguous(shape),
        DType::F32,
    )
}

/// `tensor`, made contiguous if it is not.
pub fn contiguous(tensor: FlexTensor) -> FlexTensor {
    if tensor.is_contiguous() {
        tensor
    } else {
        tensor.to_contiguous()
    }
}

/// The values of a contiguous f32 tensor.
pub fn values(tensor: &FlexTensor) -> &[f32] {
    let (start, end) = tensor
        .layout()
        .contiguous_offsets()
        .expect("a contiguous tensor");
    &tensor.storage::<f32>()[start..end]
}

/// The dimensions of a tensor.
pub fn dims(tensor: &FlexTensor) -> Vec<usize> {
    tensor.layout().shape().iter().copied().collect()
}
