//! Run-time CPU feature detection and the [`Isa`] token that kernels dispatch on.
//!
//! An [`Isa`] value can only be obtained for an instruction set the running CPU supports,
//! so a kernel that receives one may use that instruction set without further checks.

use std::sync::OnceLock;

/// The instruction-set families the kernels have code paths for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum IsaKind {
    /// Plain Rust, one element at a time: the reference twin of every kernel.
    Scalar,
    /// x86-64 AVX2 + FMA + F16C, 8 f32 lanes.
    Avx2,
    /// x86-64 AVX-512 F/BW/DQ/VL, 16 f32 lanes.
    Avx512,
    /// AArch64 Advanced SIMD, 4 f32 lanes.
    Neon,
}

impl IsaKind {
    /// Lower-case name as accepted by `M2TOK_ISA` and printed by benches.
    pub fn name(self) -> &'static str {
        match self {
            IsaKind::Scalar => "scalar",
            IsaKind::Avx2 => "avx2",
            IsaKind::Avx512 => "avx512",
            IsaKind::Neon => "neon",
        }
    }

    /// Parses a name as produced by [`IsaKind::name`].
    pub fn from_name(s: &str) -> Option<IsaKind> {
        match s.trim().to_ascii_lowercase().as_str() {
            "scalar" | "portable" => Some(IsaKind::Scalar),
            "avx2" => Some(IsaKind::Avx2),
            "avx512" | "avx-512" => Some(IsaKind::Avx512),
            "neon" => Some(IsaKind::Neon),
            _ => None,
        }
    }

    fn supported(self) -> bool {
        match self {
            IsaKind::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            IsaKind::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                    && std::arch::is_x86_feature_detected!("f16c")
            }
            #[cfg(target_arch = "x86_64")]
            IsaKind::Avx512 => {
                IsaKind::Avx2.supported()
                    && std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512dq")
                    && std::arch::is_x86_feature_detected!("avx512vl")
            }
            #[cfg(target_arch = "aarch64")]
            IsaKind::Neon => std::arch::is_aarch64_feature_detected!("neon"),
            #[allow(unreachable_patterns)]
            _ => false,
        }
    }
}

/// Proof that the CPU supports an instruction set; kernels take it to choose a code path.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Isa(IsaKind);

impl Isa {
    /// The scalar reference path, available everywhere.
    pub const SCALAR: Isa = Isa(IsaKind::Scalar);

    /// The instruction set named, if this CPU supports it.
    pub fn new(kind: IsaKind) -> Option<Isa> {
        kind.supported().then_some(Isa(kind))
    }

    /// The best supported instruction set, or the one named by the environment variable
    /// `M2TOK_ISA` (`scalar`, `avx2`, `avx512`, `neon`) when that one is supported.
    /// Detected once per process.
    pub fn detect() -> Isa {
        static DETECTED: OnceLock<Isa> = OnceLock::new();
        *DETECTED.get_or_init(|| {
            if let Some(kind) = std::env::var("M2TOK_ISA")
                .ok()
                .and_then(|s| IsaKind::from_name(&s))
                && let Some(isa) = Isa::new(kind)
            {
                return isa;
            }
            Isa::best()
        })
    }

    /// The widest supported instruction set, ignoring `M2TOK_ISA`.
    pub fn best() -> Isa {
        [IsaKind::Avx512, IsaKind::Avx2, IsaKind::Neon]
            .into_iter()
            .find_map(Isa::new)
            .unwrap_or(Isa::SCALAR)
    }

    /// Every instruction set this CPU supports, scalar first.
    pub fn all_supported() -> impl Iterator<Item = Isa> {
        [
            IsaKind::Scalar,
            IsaKind::Avx2,
            IsaKind::Avx512,
            IsaKind::Neon,
        ]
        .into_iter()
        .filter_map(Isa::new)
    }

    /// Which family this is.
    pub fn kind(self) -> IsaKind {
        self.0
    }

    /// Lower-case name of the family.
    pub fn name(self) -> &'static str {
        self.0.name()
    }
}

/// Capabilities a run can require with `M2TOK_EXPECT` (comma-separated): the machine
/// kind CI runs on has them, so a detection or permission regression fails the tests
/// instead of skipping the fast path quietly.
pub const CAPABILITIES: &[&str] = &["avx2", "avx512", "vnni", "amx", "neon"];

/// Whether `M2TOK_EXPECT` names capability `cap` (one of [`CAPABILITIES`]). Panics on a
/// name it does not know, so a typo cannot turn a gate off.
pub fn expected(cap: &str) -> bool {
    let Ok(list) = std::env::var("M2TOK_EXPECT") else {
        return false;
    };
    let mut found = false;
    for c in list.split(',').map(str::trim).filter(|c| !c.is_empty()) {
        assert!(
            CAPABILITIES.contains(&c),
            "M2TOK_EXPECT names {c:?}; known: {CAPABILITIES:?}"
        );
        found |= c == cap;
    }
    found
}

/// For tests of a fast path: `true` if capability `cap` is usable (`available`). When it
/// is not, panics if `M2TOK_EXPECT` names it, and otherwise says on stderr that the path
/// is not exercised and returns `false`.
pub fn require(cap: &str, available: bool) -> bool {
    if available {
        return true;
    }
    assert!(
        !expected(cap),
        "{cap} is expected (M2TOK_EXPECT) but not usable in this run: detection, an override (M2TOK_ISA, M2TOK_AMX) or a permission turned it off"
    );
    eprintln!("{cap} not usable here; its path is not exercised");
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_widest_path_of_this_architecture_is_detected() {
        let best = Isa::best();
        #[cfg(target_arch = "aarch64")]
        assert_eq!(best.kind(), IsaKind::Neon, "NEON is baseline on AArch64");
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            assert_ne!(best.kind(), IsaKind::Scalar);
        }
        assert!(Isa::all_supported().any(|i| i == best));
        // Under M2TOK_EXPECT the widest expected path must be the one detected for use.
        let det = Isa::detect().kind();
        for (cap, kind) in [
            ("avx2", IsaKind::Avx2),
            ("avx512", IsaKind::Avx512),
            ("neon", IsaKind::Neon),
        ] {
            if expected(cap) {
                assert!(
                    require(cap, Isa::new(kind).is_some()),
                    "{cap} expected but not supported"
                );
            }
        }
        if expected("avx512") {
            assert_eq!(det, IsaKind::Avx512, "AVX-512 expected, {det:?} in use");
        } else if expected("avx2") {
            assert!(
                matches!(det, IsaKind::Avx2 | IsaKind::Avx512),
                "{det:?} in use"
            );
        } else if expected("neon") {
            assert_eq!(det, IsaKind::Neon);
        }
        assert_eq!(Isa::all_supported().next(), Some(Isa::SCALAR));
        assert_eq!(IsaKind::from_name("AVX-512"), Some(IsaKind::Avx512));
        assert_eq!(IsaKind::from_name("sse"), None);
    }
}
