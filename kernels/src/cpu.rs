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

/// An extension beyond the vector width that some kernels use. An [`Isa`] carries the
/// ones usable under it: each needs its family (AVX-512 for `Vnni512`, `Bf16` and `Amx`;
/// AVX2 or AVX-512 for `AvxVnni`; NEON for `DotProd` and `I8mm`), so capping the family with
/// `M2TOK_ISA` also turns off what lies beyond it, as on a machine that lacks them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Cap {
    /// AVX-512 VNNI (`vpdpbusd` on 512-bit vectors): int8 dot products.
    Vnni512,
    /// AVX-VNNI (the VEX-encoded `vpdpbusd` on 256-bit vectors, on AVX2 machines).
    AvxVnni,
    /// AVX-512 BF16 (`vdpbf16ps`).
    Bf16,
    /// AMX-TILE + AMX-BF16, with the kernel's permission and a passing probe; off when
    /// `M2TOK_AMX=0`.
    Amx,
    /// The AArch64 dot-product extension (`sdot`/`udot`).
    DotProd,
    /// The AArch64 int8 matrix-multiply extension (`smmla`).
    I8mm,
}

impl Cap {
    /// Every capability, in bit order.
    pub const ALL: [Cap; 6] = [
        Cap::Vnni512,
        Cap::AvxVnni,
        Cap::Bf16,
        Cap::Amx,
        Cap::DotProd,
        Cap::I8mm,
    ];

    /// Lower-case name, as benches print it.
    pub fn name(self) -> &'static str {
        match self {
            Cap::Vnni512 => "vnni",
            Cap::AvxVnni => "avxvnni",
            Cap::Bf16 => "bf16",
            Cap::Amx => "amx",
            Cap::DotProd => "dotprod",
            Cap::I8mm => "i8mm",
        }
    }

    fn bit(self) -> u8 {
        1 << self as u8
    }

    /// Whether this CPU (and, for AMX, this process) can use it under family `kind`.
    fn usable_under(self, kind: IsaKind) -> bool {
        match self {
            #[cfg(target_arch = "x86_64")]
            Cap::Vnni512 => {
                kind == IsaKind::Avx512 && std::arch::is_x86_feature_detected!("avx512vnni")
            }
            #[cfg(target_arch = "x86_64")]
            Cap::AvxVnni => {
                matches!(kind, IsaKind::Avx2 | IsaKind::Avx512)
                    && std::arch::is_x86_feature_detected!("avxvnni")
            }
            #[cfg(target_arch = "x86_64")]
            Cap::Bf16 => {
                kind == IsaKind::Avx512 && std::arch::is_x86_feature_detected!("avx512bf16")
            }
            #[cfg(target_arch = "x86_64")]
            Cap::Amx => kind == IsaKind::Avx512 && amx_usable(),
            #[cfg(target_arch = "aarch64")]
            Cap::DotProd => {
                kind == IsaKind::Neon && std::arch::is_aarch64_feature_detected!("dotprod")
            }
            #[cfg(target_arch = "aarch64")]
            Cap::I8mm => kind == IsaKind::Neon && std::arch::is_aarch64_feature_detected!("i8mm"),
            #[allow(unreachable_patterns)]
            _ => {
                let _ = kind;
                false
            }
        }
    }
}

/// AMX in this process: not refused by `M2TOK_AMX=0`, and the probe passed. Once per process.
#[cfg(target_arch = "x86_64")]
fn amx_usable() -> bool {
    static USABLE: OnceLock<bool> = OnceLock::new();
    *USABLE.get_or_init(|| {
        !std::env::var("M2TOK_AMX").is_ok_and(|v| v == "0") && crate::matmul::amx::probe()
    })
}

/// Proof that the CPU supports an instruction set, with the capabilities usable under it;
/// kernels take it to choose a code path.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Isa {
    kind: IsaKind,
    caps: u8,
}

impl Isa {
    /// The scalar reference path, available everywhere, with no capabilities.
    pub const SCALAR: Isa = Isa {
        kind: IsaKind::Scalar,
        caps: 0,
    };

    /// The instruction set named, with every capability usable under it, if this CPU
    /// supports it.
    pub fn new(kind: IsaKind) -> Option<Isa> {
        if !kind.supported() {
            return None;
        }
        let caps = Cap::ALL
            .into_iter()
            .filter(|c| c.usable_under(kind))
            .fold(0, |acc, c| acc | c.bit());
        Some(Isa { kind, caps })
    }

    /// The best supported instruction set, or the one named by the environment variable
    /// `M2TOK_ISA` (`scalar`, `avx2`, `avx512`, `neon`) when that one is supported,
    /// without the capabilities `M2TOK_CAPS_OFF` names (comma-separated [`Cap::name`]s,
    /// e.g. `vnni,bf16`: an AVX-512 CPU without them, measured on one that has them).
    /// Detected once per process.
    pub fn detect() -> Isa {
        static DETECTED: OnceLock<Isa> = OnceLock::new();
        *DETECTED.get_or_init(|| {
            let isa = std::env::var("M2TOK_ISA")
                .ok()
                .and_then(|s| IsaKind::from_name(&s))
                .and_then(Isa::new)
                .unwrap_or_else(Isa::best);
            let off = std::env::var("M2TOK_CAPS_OFF").unwrap_or_default();
            caps_off(isa, &off)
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
        self.kind
    }

    /// Lower-case name of the family.
    pub fn name(self) -> &'static str {
        self.kind.name()
    }

    /// Whether capability `cap` may be used under this token.
    pub fn has(self, cap: Cap) -> bool {
        self.caps & cap.bit() != 0
    }

    /// The same family without `cap` (a token may always claim less than the CPU has).
    pub fn without(self, cap: Cap) -> Isa {
        Isa {
            kind: self.kind,
            caps: self.caps & !cap.bit(),
        }
    }

    /// The capabilities this token carries, for logs and bench headers.
    pub fn caps(self) -> impl Iterator<Item = Cap> {
        Cap::ALL.into_iter().filter(move |&c| self.has(c))
    }
}

/// `isa` without the capabilities named in `list` (comma-separated [`Cap::name`]s); a
/// name that is no capability is reported on stderr and ignored, so that a typo does not
/// stop a daemon (the tests' `M2TOK_EXPECT` catches a capability left on).
fn caps_off(isa: Isa, list: &str) -> Isa {
    let mut out = isa;
    for name in list.split(',').map(str::trim).filter(|n| !n.is_empty()) {
        match Cap::ALL.into_iter().find(|c| c.name() == name) {
            Some(cap) => out = out.without(cap),
            None => eprintln!(
                "M2TOK_CAPS_OFF: {name:?} is not a capability (known: {:?}); ignored",
                Cap::ALL.map(Cap::name)
            ),
        }
    }
    out
}

/// Capabilities a run can require with `M2TOK_EXPECT` (comma-separated): the machine
/// kind CI runs on has them, so a detection or permission regression fails the tests
/// instead of skipping the fast path quietly.
pub const CAPABILITIES: &[&str] = &[
    "avx2", "avx512", "vnni", "avxvnni", "bf16", "amx", "neon", "i8mm",
];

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
        "{cap} is expected (M2TOK_EXPECT) but not usable in this run: detection, an override (M2TOK_ISA, M2TOK_AMX, M2TOK_CAPS_OFF) or a permission turned it off"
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
        // Capabilities follow their family: none on the scalar token, and a token
        // may drop one but never gain one.
        assert_eq!(Isa::SCALAR.caps().count(), 0);
        for isa in Isa::all_supported() {
            for cap in isa.caps() {
                assert!(!isa.without(cap).has(cap));
                assert_ne!(isa.kind(), IsaKind::Scalar, "{cap:?} on the scalar path");
            }
        }
        // M2TOK_CAPS_OFF's parsing: named capabilities go, others stay, junk is ignored.
        let best = Isa::best();
        let off = caps_off(best, " vnni, bf16 ,nonsense,,");
        for cap in best.caps() {
            assert_eq!(
                off.has(cap),
                !matches!(cap, Cap::Vnni512 | Cap::Bf16),
                "{cap:?}"
            );
        }
        assert_eq!(off.kind(), best.kind());
        if let Some(avx2) = Isa::new(IsaKind::Avx2) {
            for cap in [Cap::Vnni512, Cap::Bf16, Cap::Amx] {
                assert!(!avx2.has(cap), "{cap:?} under AVX2");
            }
        }
    }
}
