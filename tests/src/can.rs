//! A fake CAN bus for the Piper driver: a Unix `SOCK_SEQPACKET` socketpair carries the
//! 16-byte `can_frame` records a CAN socket would (this machine's kernel has no vcan), and
//! helpers that play the arm's side.

use m2tok_runtime::robot::piper::{id, rad_to_mdeg};
use socketcan::{CanFrame, CanSocket, EmbeddedFrame, Socket, StandardId};
use std::os::fd::{FromRawFd, OwnedFd};

/// Two connected descriptors, each closed on exec.
pub fn raw_pair() -> (OwnedFd, OwnedFd) {
    let mut fds = [0; 2];
    // SAFETY: socketpair writes two new descriptors into `fds`.
    let r = unsafe {
        libc::socketpair(
            libc::AF_UNIX,
            libc::SOCK_SEQPACKET | libc::SOCK_CLOEXEC,
            0,
            fds.as_mut_ptr(),
        )
    };
    assert_eq!(r, 0, "socketpair: {}", std::io::Error::last_os_error());
    // SAFETY: both descriptors are fresh and owned from here on.
    unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) }
}

/// The driver's socket and the fake arm's socket.
pub fn socket_pair() -> (CanSocket, CanSocket) {
    let (a, b) = raw_pair();
    (CanSocket::from(a), CanSocket::from(b))
}

/// Sends one frame from the fake arm's side; false if the bus refused it.
pub fn send(fake: &CanSocket, id: u16, data: [u8; 8]) -> bool {
    let f = CanFrame::new(StandardId::new(id).expect("an 11-bit id"), &data).expect("8 bytes");
    fake.write_frame(&f).is_ok()
}

fn pair(a: i32, b: i32) -> [u8; 8] {
    let mut d = [0u8; 8];
    d[..4].copy_from_slice(&a.to_be_bytes());
    d[4..].copy_from_slice(&b.to_be_bytes());
    d
}

/// The arm reports its position: joints in rad, the gripper as opening 0..1 of 70 mm
/// (frames 0x2A5–0x2A8); false if the bus refused a frame.
pub fn send_feedback(fake: &CanSocket, q: &[f32; 7]) -> bool {
    let m = |j: usize| rad_to_mdeg(q[j]);
    let mut g = [0u8; 8];
    g[..4].copy_from_slice(&((q[6] * 70_000.0).round() as i32).to_be_bytes());
    send(fake, id::FB_12, pair(m(0), m(1)))
        & send(fake, id::FB_34, pair(m(2), m(3)))
        & send(fake, id::FB_56, pair(m(4), m(5)))
        & send(fake, id::FB_GRIPPER, g)
}
