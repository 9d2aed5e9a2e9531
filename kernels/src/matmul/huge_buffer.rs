//! A large zeroed `u16` buffer in its own anonymous mapping, backed by transparent huge
//! pages where the kernel allows (`MADV_HUGEPAGE`): for weights packed once at load,
//! which products then stream. 2 MiB pages cut the page faults of filling 1.5 GB (and
//! the TLB misses of streaming it) by a factor of 512.

/// Zero-initialised `u16` storage of a fixed length; 4 KiB-aligned (so 64-byte tile
/// rows never straddle cache lines).
pub struct HugeBuffer {
    ptr: std::ptr::NonNull<u16>,
    len: usize,
    map: (*mut libc::c_void, usize),
}

// SAFETY: the buffer is plain memory owned by this value; shared access is read-only.
unsafe impl Send for HugeBuffer {}
unsafe impl Sync for HugeBuffer {}

const HUGE_PAGE: usize = 2 << 20;

/// Whether to ask for huge pages: yes unless `M2TOK_THP=0` (when the kernel's direct
/// compaction makes filling them slow at load, and a faster start matters more).
fn huge_pages_wanted() -> bool {
    !std::env::var("M2TOK_THP").is_ok_and(|v| v == "0")
}

impl HugeBuffer {
    /// `len` zeroed values, or `None` when the mapping cannot be made.
    pub fn zeroed(len: usize) -> Option<HugeBuffer> {
        let bytes = len.checked_mul(2)?.max(1);
        // Room to start at a 2 MiB boundary, where huge pages can back the range.
        let map_len = bytes.checked_add(HUGE_PAGE)?;
        // SAFETY: an anonymous private mapping with no address hint touches no memory
        // of this process.
        let base = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                map_len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                -1,
                0,
            )
        };
        if base == libc::MAP_FAILED {
            return None;
        }
        let start = (base as usize).next_multiple_of(HUGE_PAGE);
        #[cfg(target_os = "linux")]
        if huge_pages_wanted() {
            // SAFETY: advice on a range inside the mapping just made; failure only means
            // ordinary pages.
            unsafe {
                libc::madvise(start as *mut libc::c_void, bytes, libc::MADV_HUGEPAGE);
            }
        }
        Some(HugeBuffer {
            ptr: std::ptr::NonNull::new(start as *mut u16)?,
            len,
            map: (base, map_len),
        })
    }

    /// The values.
    pub fn as_slice(&self) -> &[u16] {
        // SAFETY: `len` u16 inside the mapping, zero-filled by the kernel or written since.
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr(), self.len) }
    }

    /// The values, writable.
    pub fn as_mut_slice(&mut self) -> &mut [u16] {
        // SAFETY: as in `as_slice`; `&mut self` makes the access exclusive.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.as_ptr(), self.len) }
    }

    /// Bytes of the values (not counting the alignment slack).
    pub fn bytes(&self) -> usize {
        self.len * 2
    }
}

impl Drop for HugeBuffer {
    fn drop(&mut self) {
        // SAFETY: unmaps exactly the mapping made in `zeroed`, after which no slice of it
        // can be alive (they borrow `self`).
        unsafe { libc::munmap(self.map.0, self.map.1) };
    }
}

#[cfg(test)]
mod tests {
    use super::HugeBuffer;

    #[test]
    fn starts_zeroed_keeps_writes_and_is_aligned() {
        let mut b = HugeBuffer::zeroed(3 << 20).unwrap();
        assert_eq!(b.as_slice().as_ptr() as usize % 4096, 0);
        assert!(b.as_slice().iter().all(|&v| v == 0));
        let n = b.as_slice().len();
        b.as_mut_slice()[n - 1] = 7;
        b.as_mut_slice()[0] = 3;
        assert_eq!((b.as_slice()[0], b.as_slice()[n - 1]), (3, 7));
        assert_eq!(b.bytes(), 6 << 20);
        assert!(HugeBuffer::zeroed(usize::MAX).is_none());
    }
}
