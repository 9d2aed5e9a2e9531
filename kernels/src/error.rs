//! The error every kernel returns when its shapes do not fit together.

/// A kernel was called with buffers whose sizes disagree with the stated shapes.
/// Kernels check shapes once, at their boundary, and never read or write out of bounds.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KernelError {
    /// A buffer's length differs from what the shapes require.
    #[error("{kernel}: {what} has {got} elements, expected {expected}")]
    Len {
        /// The kernel that rejected the call.
        kernel: &'static str,
        /// Which argument.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The length the shapes require.
        expected: usize,
    },
    /// Shapes that cannot work together (zero sizes, indivisible heads, bad blocks).
    #[error("{kernel}: {reason}")]
    Shape {
        /// The kernel that rejected the call.
        kernel: &'static str,
        /// What is wrong.
        reason: &'static str,
    },
    /// Memory for a kernel's own storage (weights packed at load) could not be had.
    #[error("{kernel}: cannot get {bytes} bytes of memory")]
    Memory {
        /// The kernel that asked.
        kernel: &'static str,
        /// How many bytes.
        bytes: usize,
    },
    /// A thread running part of the kernel panicked (a bug, never bad input); the output
    /// is incomplete.
    #[error("{kernel}: a thread panicked while running it")]
    ThreadPanicked {
        /// The kernel whose job panicked.
        kernel: &'static str,
    },
    /// The requested code path does not exist on this CPU.
    #[error("{kernel}: not available on this CPU: {reason}")]
    Unsupported {
        /// The kernel that rejected the call.
        kernel: &'static str,
        /// What is missing.
        reason: &'static str,
    },
}

/// Checks `got == expected`, naming the argument on failure.
pub(crate) fn check_len(
    kernel: &'static str,
    what: &'static str,
    got: usize,
    expected: usize,
) -> Result<(), KernelError> {
    if got == expected {
        Ok(())
    } else {
        Err(KernelError::Len {
            kernel,
            what,
            got,
            expected,
        })
    }
}

/// Fails with `reason` unless `ok`.
pub(crate) fn check(
    kernel: &'static str,
    ok: bool,
    reason: &'static str,
) -> Result<(), KernelError> {
    if ok {
        Ok(())
    } else {
        Err(KernelError::Shape { kernel, reason })
    }
}

/// Fails unless `scratch` holds at least `need` elements.
pub(crate) fn check_scratch(
    kernel: &'static str,
    got: usize,
    need: usize,
) -> Result<(), KernelError> {
    if got >= need {
        Ok(())
    } else {
        Err(KernelError::Len {
            kernel,
            what: "scratch",
            got,
            expected: need,
        })
    }
}
