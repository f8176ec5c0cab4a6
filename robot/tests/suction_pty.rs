//! The serial suction protocol against a pseudo-terminal: the device end
//! reads exactly `s` on open (the state starts known: off), then `g` and `s`.

use std::ffi::CStr;
use std::time::{Duration, Instant};

use robot::suction::{SerialSuction, Suction, SuctionState};

/// Opens a pseudo-terminal pair: the master fd and the slave's path.
fn pty() -> (libc::c_int, String) {
    let (mut master, mut slave) = (0, 0);
    let mut name = [0 as libc::c_char; 128];
    // SAFETY: openpty writes the two fds and at most a path into `name`.
    let r = unsafe {
        libc::openpty(
            &mut master,
            &mut slave,
            name.as_mut_ptr(),
            std::ptr::null(),
            std::ptr::null(),
        )
    };
    assert_eq!(r, 0, "openpty: {}", std::io::Error::last_os_error());
    // SAFETY: openpty wrote a NUL-terminated path.
    let path = unsafe { CStr::from_ptr(name.as_ptr()) }
        .to_string_lossy()
        .into_owned();
    // The device end is kept open by the master; the slave fd is not needed.
    // SAFETY: `slave` is an fd openpty returned and nothing else owns.
    unsafe { libc::close(slave) };
    (master, path)
}

/// Reads what arrived on the master within `wait`.
fn read_available(master: libc::c_int, wait: Duration) -> Vec<u8> {
    let mut out = Vec::new();
    let end = Instant::now() + wait;
    while Instant::now() < end {
        let mut fds = libc::pollfd {
            fd: master,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd.
        let n = unsafe { libc::poll(&mut fds, 1, 50) };
        if n > 0 {
            let mut buf = [0u8; 64];
            // SAFETY: reads at most buf.len() bytes into buf.
            let k = unsafe { libc::read(master, buf.as_mut_ptr().cast(), buf.len()) };
            if k > 0 {
                out.extend_from_slice(&buf[..k as usize]);
            }
        } else if !out.is_empty() {
            break;
        }
    }
    out
}

#[test]
fn the_serial_suction_sends_g_for_on_and_s_for_off() {
    let (master, path) = pty();
    let mut s = SerialSuction::open(&path).expect("the pty opens as a serial port");
    assert_eq!(s.state(), SuctionState::Off);
    assert_eq!(read_available(master, Duration::from_secs(2)), b"s");
    s.on().unwrap();
    assert_eq!(s.state(), SuctionState::On);
    assert_eq!(read_available(master, Duration::from_secs(2)), b"g");
    s.off().unwrap();
    assert_eq!(read_available(master, Duration::from_secs(2)), b"s");
    assert_eq!(s.state(), SuctionState::Off);
    // SAFETY: our fd.
    unsafe { libc::close(master) };
}

#[test]
fn a_missing_device_is_a_clear_error() {
    let e = match SerialSuction::open("/dev/does-not-exist-ttyACM9") {
        Err(e) => e,
        Ok(_) => panic!("opened a device that does not exist"),
    };
    assert!(e.to_string().contains("/dev/does-not-exist-ttyACM9"), "{e}");
}
