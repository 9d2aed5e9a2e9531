//! One allocation holding every working buffer of a model, laid out at load time.
//!
//! The pattern is faer's scratch query: each stage states what it needs
//! ([`ArenaLayout::add`]), the arena is allocated once, and stages borrow their buffers
//! by handle. Buffers are 64-byte aligned (cache lines, AVX-512 vectors) and never
//! overlap, so several can be borrowed mutably at once.

use std::marker::PhantomData;

/// Alignment of every buffer, bytes.
pub const ALIGN: usize = 64;

#[repr(C, align(64))]
#[derive(Clone, Copy)]
struct Line([u8; ALIGN]);

/// Element types a buffer may hold: plain data valid for every bit pattern.
///
/// # Safety
/// Implementors must be `Copy`, have no padding and accept any bit pattern, with an
/// alignment dividing 64.
pub unsafe trait Pod: Copy + 'static {}
// SAFETY: primitive numbers satisfy every requirement.
unsafe impl Pod for f32 {}
// SAFETY: as above.
unsafe impl Pod for u16 {}
// SAFETY: as above.
unsafe impl Pod for u32 {}
// SAFETY: as above.
unsafe impl Pod for u8 {}

/// Handle of one buffer of `T` in an arena built from the layout that issued it.
#[derive(Debug)]
pub struct Buf<T> {
    index: usize,
    layout_id: u64,
    _t: PhantomData<fn() -> T>,
}

impl<T> Clone for Buf<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Buf<T> {}

/// What went wrong building or using an arena.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ArenaError {
    /// The layout's total size overflows or the allocation failed.
    #[error("arena of {bytes} bytes cannot be allocated")]
    Alloc {
        /// Bytes asked for (saturated on overflow).
        bytes: usize,
    },
    /// A handle from another layout, or the same buffer twice in one borrow.
    #[error("buffer handle {0} does not belong to this arena or is borrowed twice")]
    BadHandle(String),
}

#[derive(Debug, Clone)]
struct Entry {
    name: &'static str,
    offset: usize,
    bytes: usize,
    len: usize,
}

/// The list of named buffers an arena will hold.
#[derive(Debug, Clone)]
pub struct ArenaLayout {
    id: u64,
    entries: Vec<Entry>,
    total: usize,
    overflow: bool,
}

impl Default for ArenaLayout {
    fn default() -> Self {
        Self::new()
    }
}

impl ArenaLayout {
    /// An empty layout with a process-unique identity.
    pub fn new() -> Self {
        static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
        let id = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        ArenaLayout {
            id,
            entries: Vec::new(),
            total: 0,
            overflow: false,
        }
    }

    /// Reserves a buffer of `len` values of `T` named `name`.
    pub fn add<T: Pod>(&mut self, name: &'static str, len: usize) -> Buf<T> {
        let bytes = len.checked_mul(std::mem::size_of::<T>());
        let padded = bytes.and_then(|b| b.checked_next_multiple_of(ALIGN));
        match (padded, bytes) {
            (Some(p), Some(b)) if self.total.checked_add(p).is_some() => {
                self.entries.push(Entry {
                    name,
                    offset: self.total,
                    bytes: b,
                    len,
                });
                self.total += p;
            }
            _ => {
                self.overflow = true;
                self.entries.push(Entry {
                    name,
                    offset: 0,
                    bytes: 0,
                    len: 0,
                });
            }
        }
        Buf {
            index: self.entries.len() - 1,
            layout_id: self.id,
            _t: PhantomData,
        }
    }

    /// Bytes the arena will allocate.
    pub fn total_bytes(&self) -> usize {
        if self.overflow {
            usize::MAX
        } else {
            self.total
        }
    }

    /// `(name, bytes)` of every buffer, in order: for start-up logs.
    pub fn buffers(&self) -> impl Iterator<Item = (&'static str, usize)> + '_ {
        self.entries.iter().map(|e| (e.name, e.bytes))
    }
}

/// The allocated buffers of one layout.
pub struct Arena {
    lines: Vec<Line>,
    layout: ArenaLayout,
}

impl std::fmt::Debug for Arena {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Arena({} buffers, {} bytes)",
            self.layout.entries.len(),
            self.layout.total
        )
    }
}

impl Arena {
    /// Allocates (zeroed) every buffer of `layout` at once; fails instead of aborting when
    /// memory is short.
    pub fn new(layout: ArenaLayout) -> Result<Arena, ArenaError> {
        let bytes = layout.total_bytes();
        if layout.overflow {
            return Err(ArenaError::Alloc { bytes });
        }
        let n = bytes / ALIGN;
        let mut lines = Vec::new();
        lines
            .try_reserve_exact(n)
            .map_err(|_| ArenaError::Alloc { bytes })?;
        lines.resize(n, Line([0; ALIGN]));
        Ok(Arena { lines, layout })
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.lines.len() * ALIGN
    }

    fn entry<T>(&self, b: Buf<T>) -> Result<&Entry, ArenaError> {
        if b.layout_id != self.layout.id {
            return Err(ArenaError::BadHandle(format!("#{}", b.index)));
        }
        self.layout
            .entries
            .get(b.index)
            .ok_or_else(|| ArenaError::BadHandle(format!("#{}", b.index)))
    }

    /// Shared view of buffer `b`.
    pub fn get<T: Pod>(&self, b: Buf<T>) -> Result<&[T], ArenaError> {
        let e = self.entry(b)?;
        let base = self.lines.as_ptr() as *const u8;
        // SAFETY: the entry lies inside the allocation, is 64-byte aligned, and T is Pod.
        Ok(unsafe { std::slice::from_raw_parts(base.add(e.offset) as *const T, e.len) })
    }

    /// Mutable view of buffer `b`.
    pub fn get_mut<T: Pod>(&mut self, b: Buf<T>) -> Result<&mut [T], ArenaError> {
        let [s] = self.get_many_mut([b])?;
        Ok(s)
    }

    /// Mutable views of `N` distinct buffers of one type at once.
    pub fn get_many_mut<T: Pod, const N: usize>(
        &mut self,
        bufs: [Buf<T>; N],
    ) -> Result<[&mut [T]; N], ArenaError> {
        for (i, a) in bufs.iter().enumerate() {
            let e = self.entry(*a)?;
            if bufs[..i].iter().any(|b| b.index == a.index) {
                return Err(ArenaError::BadHandle(e.name.to_string()));
            }
        }
        let base = self.lines.as_mut_ptr() as *mut u8;
        let entries = &self.layout.entries;
        // SAFETY: entries of distinct buffers never overlap (the layout assigns disjoint
        // ranges), each lies inside the allocation and is aligned, and T is Pod; the
        // returned borrows are tied to `&mut self`.
        Ok(bufs.map(|b| {
            let e = &entries[b.index];
            unsafe { std::slice::from_raw_parts_mut(base.add(e.offset) as *mut T, e.len) }
        }))
    }

    /// A shared view of buffer `a` and a mutable view of a different buffer `b`, of any
    /// two element types.
    pub fn get_ref_mut<A: Pod, B: Pod>(
        &mut self,
        a: Buf<A>,
        b: Buf<B>,
    ) -> Result<(&[A], &mut [B]), ArenaError> {
        let (ea, eb) = (self.entry(a)?.clone(), self.entry(b)?.clone());
        if a.index == b.index {
            return Err(ArenaError::BadHandle(ea.name.to_string()));
        }
        let base = self.lines.as_mut_ptr() as *mut u8;
        // SAFETY: as in `get_many_mut`: distinct entries are disjoint, inside the
        // allocation, aligned, and both types are Pod.
        unsafe {
            Ok((
                std::slice::from_raw_parts(base.add(ea.offset) as *const A, ea.len),
                std::slice::from_raw_parts_mut(base.add(eb.offset) as *mut B, eb.len),
            ))
        }
    }

    /// Hands out buffers one by one, each at most once, for as long as `self` is
    /// borrowed: how a stage's buffer struct ([`arena_buffers!`]) is filled by name.
    pub fn split(&mut self) -> Split<'_> {
        Split {
            base: self.lines.as_mut_ptr() as *mut u8,
            layout: &self.layout,
            taken: std::cell::Cell::new([0; SPLIT_WORDS]),
        }
    }

    /// Buffer name, for error messages.
    pub fn name<T>(&self, b: Buf<T>) -> &'static str {
        self.entry(b).map_or("?", |e| e.name)
    }
}

/// Words of the taken-set of a [`Split`]: 64 buffers each.
const SPLIT_WORDS: usize = 4;

/// Mutable views of distinct buffers of one arena, taken by handle while the arena is
/// borrowed ([`Arena::split`]). Taking a buffer twice is an error, not aliasing.
pub struct Split<'b> {
    base: *mut u8,
    layout: &'b ArenaLayout,
    taken: std::cell::Cell<[u64; SPLIT_WORDS]>,
}

impl<'b> Split<'b> {
    /// The buffer `b`, for the rest of the arena's borrow.
    pub fn take<T: Pod>(&self, b: Buf<T>) -> Result<&'b mut [T], ArenaError> {
        let bad = || {
            let name = self.layout.entries.get(b.index).map_or("?", |e| e.name);
            ArenaError::BadHandle(format!("{name} (#{})", b.index))
        };
        if b.layout_id != self.layout.id || b.index >= SPLIT_WORDS * 64 {
            return Err(bad());
        }
        let e = self.layout.entries.get(b.index).ok_or_else(bad)?;
        let mut taken = self.taken.get();
        let (word, bit) = (b.index / 64, 1u64 << (b.index % 64));
        if taken[word] & bit != 0 {
            return Err(bad());
        }
        taken[word] |= bit;
        self.taken.set(taken);
        // SAFETY: entries of distinct buffers never overlap and this one is handed out
        // once per split; it lies inside the allocation, is aligned, and T is Pod. The
        // split holds the arena's exclusive borrow for 'b.
        Ok(unsafe { std::slice::from_raw_parts_mut(self.base.add(e.offset) as *mut T, e.len) })
    }
}

/// Declares the buffers one stage receives: a struct of borrowed slices (what the stage
/// works on, each field documented with its shape) and a struct of their arena handles
/// with a `borrow` method that fills the first from an arena by name. A buffer may appear
/// in several stages' structs; one borrow takes each of its buffers once.
///
/// ```
/// m2tok_runtime::arena_buffers! {
///     /// Buffers of a toy stage.
///     pub struct ToyBuffers / ToyHandles {
///         /// `[n]` input.
///         x: f32,
///         /// `[n]` token ids.
///         ids: u32,
///     }
/// }
/// let mut l = m2tok_runtime::ArenaLayout::new();
/// let h = ToyHandles { x: l.add("x", 4), ids: l.add("ids", 2) };
/// let mut arena = m2tok_runtime::Arena::new(l).unwrap();
/// let b = h.borrow(&mut arena).unwrap();
/// b.x[3] = 1.0;
/// b.ids[1] = 7;
/// assert_eq!((b.x.len(), b.ids.len()), (4, 2));
/// ```
#[macro_export]
macro_rules! arena_buffers {
    (
        $(#[$meta:meta])*
        pub struct $bufs:ident / $handles:ident {
            $( $(#[$fmeta:meta])* $field:ident : $ty:ty ),* $(,)?
        }
    ) => {
        $(#[$meta])*
        pub struct $bufs<'b> {
            $( $(#[$fmeta])* pub $field: &'b mut [$ty], )*
        }

        #[doc = concat!("Arena handles of [`", stringify!($bufs), "`], issued by the layout.")]
        #[derive(Clone, Copy, Debug)]
        pub struct $handles {
            $(
                #[doc = concat!("Handle of `", stringify!($field), "`.")]
                pub $field: $crate::arena::Buf<$ty>,
            )*
        }

        impl $handles {
            /// Borrows every buffer of the stage from `arena` at once.
            pub fn borrow<'b>(
                &self,
                arena: &'b mut $crate::arena::Arena,
            ) -> ::std::result::Result<$bufs<'b>, $crate::arena::ArenaError> {
                let split = arena.split();
                Ok($bufs { $( $field: split.take(self.$field)?, )* })
            }
        }
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buffers_are_aligned_disjoint_and_typed() {
        let mut l = ArenaLayout::new();
        let a = l.add::<f32>("hidden", 896);
        let b = l.add::<u16>("bf16_scratch", 3);
        let c = l.add::<f32>("logits", 256);
        assert_eq!(l.total_bytes(), 896 * 4 + 64 + 1024);
        let mut arena = Arena::new(l).unwrap();
        let [x, y] = arena.get_many_mut([a, c]).unwrap();
        x.fill(1.0);
        y.fill(2.0);
        assert_eq!(arena.get(b).unwrap().len(), 3);
        assert_eq!(arena.get(a).unwrap().as_ptr() as usize % ALIGN, 0);
        assert_eq!(arena.get(b).unwrap().as_ptr() as usize % ALIGN, 0);
        assert!(arena.get(a).unwrap().iter().all(|&v| v == 1.0));
        assert!(arena.get(c).unwrap().iter().all(|&v| v == 2.0));
        assert!(arena.get_many_mut([a, a]).is_err());
        assert_eq!(arena.name(c), "logits");
        // A split hands each buffer out once; a second take is an error.
        let split = arena.split();
        let x = split.take(a).unwrap();
        assert!(split.take(a).is_err());
        let y = split.take(c).unwrap();
        x[0] = 3.0;
        y[0] = 4.0;
        assert_eq!((x.len(), y.len()), (896, 256));
    }

    #[test]
    fn foreign_handles_and_huge_layouts_are_errors() {
        let mut l1 = ArenaLayout::new();
        let a = l1.add::<f32>("a", 4);
        let mut l2 = ArenaLayout::new();
        l2.add::<f32>("b", 4);
        let arena2 = Arena::new(l2).unwrap();
        assert!(arena2.get(a).is_err());
        let mut arena2 = arena2;
        assert!(arena2.split().take(a).is_err());
        let mut huge = ArenaLayout::new();
        huge.add::<f32>("too big", usize::MAX / 2);
        assert!(matches!(Arena::new(huge), Err(ArenaError::Alloc { .. })));
        let mut big = ArenaLayout::new();
        big.add::<u8>("1 PiB", 1 << 50);
        assert!(matches!(Arena::new(big), Err(ArenaError::Alloc { .. })));
    }
}
