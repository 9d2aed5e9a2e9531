//! The AMX probe: CPU flags, the kernel's permission for tile data, and one tile
//! product checked in a forked child, so a CPU or kernel that refuses tiles kills the
//! child (SIGILL), not the caller.

use super::tiles::TileConfig;
use std::arch::asm;

const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
const XFEATURE_XTILEDATA: libc::c_long = 18;

fn cpu_has_amx_bf16() -> bool {
    // CPUID.(EAX=7,ECX=0):EDX bit 22 = AMX-BF16, bit 24 = AMX-TILE.
    let r = std::arch::x86_64::__cpuid_count(7, 0);
    (r.edx >> 22) & 1 == 1 && (r.edx >> 24) & 1 == 1
}

fn request_permission() -> bool {
    // SAFETY: arch_prctl with this request only changes the process's XSAVE permissions.
    unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        ) == 0
    }
}

/// One 16×16×32 product on known values; true when every element is right.
fn self_test() -> bool {
    #[repr(C, align(64))]
    struct Buf<const N: usize>([u16; N]);
    let mut a = Buf([0u16; 16 * 32]);
    let mut b = Buf([0u16; 16 * 32]);
    for i in 0..16 {
        for kk in 0..32 {
            a.0[i * 32 + kk] = crate::dtype::f32_to_bf16(((i + kk) % 5) as f32 - 2.0);
        }
    }
    for r in 0..16 {
        for j in 0..16 {
            for p in 0..2 {
                let kk = 2 * r + p;
                b.0[r * 32 + 2 * j + p] =
                    crate::dtype::f32_to_bf16(((j * 3 + kk) % 7) as f32 - 3.0);
            }
        }
    }
    #[repr(C, align(64))]
    struct Out([f32; 256]);
    let mut c = Out([0.0; 256]);
    let cfg = TileConfig::full();
    // SAFETY: the tiles are configured before use and the buffers hold 16 rows of 64 bytes.
    unsafe {
        asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr(), options(nostack));
        asm!(
            "tilezero tmm0",
            "tileloadd tmm4, [{a} + {s}*1]",
            "tileloadd tmm6, [{b} + {s}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tilestored [{c} + {s}*1], tmm0",
            "tilerelease",
            a = in(reg) a.0.as_ptr(),
            b = in(reg) b.0.as_ptr(),
            c = in(reg) c.0.as_mut_ptr(),
            s = in(reg) 64usize,
            options(nostack),
        );
    }
    for i in 0..16 {
        for j in 0..16 {
            let mut want = 0.0f32;
            for kk in 0..32 {
                want += (((i + kk) % 5) as f32 - 2.0) * (((j * 3 + kk) % 7) as f32 - 3.0);
            }
            if c.0[i * 16 + j] != want {
                return false;
            }
        }
    }
    true
}

pub(crate) fn detect() -> bool {
    if !cpu_has_amx_bf16() {
        return false;
    }
    // Probe in a child: if tile use faults there, this process is unharmed.
    // SAFETY: the child only makes syscalls and runs allocation-free code before _exit.
    let pid = unsafe { libc::fork() };
    if pid < 0 {
        return false;
    }
    if pid == 0 {
        let ok = request_permission() && self_test();
        // SAFETY: _exit ends the child without running the parent's destructors.
        unsafe { libc::_exit(if ok { 0 } else { 1 }) };
    }
    let mut status = 0;
    // SAFETY: waiting for the child just forked.
    let waited = unsafe { libc::waitpid(pid, &mut status, 0) };
    waited == pid
        && libc::WIFEXITED(status)
        && libc::WEXITSTATUS(status) == 0
        && request_permission()
}
