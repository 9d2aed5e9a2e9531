//! The run-time overrides reach every path: under `M2TOK_ISA=avx2` nothing beyond AVX2
//! (AVX-512 VNNI, BF16, AMX) is used, under `M2TOK_AMX=0` no AMX, and under
//! `M2TOK_CAPS_OFF=vnni,bf16` neither VNNI nor BF16, whatever the CPU has. Each case runs in a child process (the detection is once per process). x86-64
//! only: the capabilities capped are x86's, and a cross-built test binary cannot re-run
//! itself without its emulator.
#![cfg(target_arch = "x86_64")]

use m2tok_kernels::matmul::{amx, int8};
use m2tok_kernels::{Cap, Isa, IsaKind};

const CHILD: &str = "M2TOK_OVERRIDES_CHILD";

/// In the child: what the overridden process may use.
fn child_checks(case: &str) {
    let isa = Isa::detect();
    match case {
        "avx2" => {
            if Isa::new(IsaKind::Avx2).is_none() {
                return; // the override is refused on a CPU without AVX2
            }
            assert_eq!(isa.kind(), IsaKind::Avx2);
            for cap in [Cap::Vnni512, Cap::Bf16, Cap::Amx] {
                assert!(!isa.has(cap), "{cap:?} under M2TOK_ISA=avx2");
            }
            assert!(!amx::is_available(), "AMX used under M2TOK_ISA=avx2");
            let kernel = int8::Int8Kernel::for_isa(isa);
            assert!(
                matches!(kernel, int8::Int8Kernel::Avx2 | int8::Int8Kernel::AvxVnni),
                "int8 products on {kernel:?} under M2TOK_ISA=avx2"
            );
        }
        "scalar" => {
            assert_eq!(isa, Isa::SCALAR);
            assert!(!amx::is_available());
            assert_eq!(int8::Int8Kernel::for_isa(isa), int8::Int8Kernel::Scalar);
        }
        "no-amx" => {
            assert!(!isa.has(Cap::Amx) && !amx::is_available());
            assert!(Isa::all_supported().all(|i| !i.has(Cap::Amx)));
        }
        "caps-off" => {
            assert!(!isa.has(Cap::Vnni512) && !isa.has(Cap::Bf16));
            assert_eq!(isa.kind(), Isa::best().kind());
            assert!(!m2tok_kernels::matmul::bf16dot::is_available(isa));
            if isa.kind() == IsaKind::Avx512 {
                assert_eq!(int8::Int8Kernel::for_isa(isa), int8::Int8Kernel::Avx512Bw);
            }
        }
        other => panic!("unknown case {other}"),
    }
}

#[test]
fn overrides_reach_every_fast_path() {
    if let Ok(case) = std::env::var(CHILD) {
        child_checks(&case);
        return;
    }
    let exe = std::env::current_exe().expect("the test binary");
    for (case, var, value) in [
        ("avx2", "M2TOK_ISA", "avx2"),
        ("scalar", "M2TOK_ISA", "scalar"),
        ("no-amx", "M2TOK_AMX", "0"),
        ("caps-off", "M2TOK_CAPS_OFF", "vnni,bf16"),
    ] {
        let out = std::process::Command::new(&exe)
            .args(["--exact", "overrides_reach_every_fast_path", "--nocapture"])
            .env(CHILD, case)
            // Only this case's override: the parent's own (a test run under
            // `M2TOK_ISA=avx2`, say) would change what the child may use.
            .env_remove("M2TOK_ISA")
            .env_remove("M2TOK_AMX")
            .env_remove("M2TOK_CAPS_OFF")
            .env(var, value)
            .env_remove("M2TOK_EXPECT")
            .output()
            .expect("run the child");
        assert!(
            out.status.success(),
            "{var}={value}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}
