//! The launcher hears its children die: SIGCHLD is blocked in the launcher
//! and read from a signalfd attached to the launcher's WaitSet, so a stage's
//! death wakes the launcher at once instead of at its next timeout. The
//! signal only says "some child changed state"; the supervisor then looks at
//! every process it started (`try_wait`), so coalesced signals lose nothing.

use anyhow::{bail, Result};
use iceoryx2_bb_posix::file_descriptor::{FileDescriptor, FileDescriptorBased};
use iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing;

/// A non-blocking signalfd that becomes readable when a child exits.
#[derive(Debug)]
pub struct ChildExits {
    fd: FileDescriptor,
}

impl ChildExits {
    /// Blocks SIGCHLD in the calling thread (and the threads it starts) and
    /// opens the signalfd that receives it instead. Children unblock it
    /// again before they exec (`process::spawn`).
    pub fn new() -> Result<Self> {
        // SAFETY: sigset and pthread_sigmask on a set we own; signalfd(2) with
        // a valid set returns a new descriptor we own or -1.
        let raw = unsafe {
            let mut set: libc::sigset_t = std::mem::zeroed();
            libc::sigemptyset(&mut set);
            libc::sigaddset(&mut set, libc::SIGCHLD);
            if libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) != 0 {
                bail!("cannot block SIGCHLD in the launcher");
            }
            libc::signalfd(-1, &set, libc::SFD_NONBLOCK | libc::SFD_CLOEXEC)
        };
        if raw < 0 {
            bail!(
                "cannot open a signalfd for SIGCHLD: {}",
                std::io::Error::last_os_error()
            );
        }
        match FileDescriptor::new(raw) {
            Some(fd) => Ok(Self { fd }),
            None => bail!("the SIGCHLD signalfd {raw} is not a valid descriptor"),
        }
    }

    /// Reads every pending SIGCHLD, so the descriptor is quiet until the next
    /// child ends. Returns whether any had arrived.
    pub fn clear(&self) -> bool {
        let mut any = false;
        let mut info = [0u8; std::mem::size_of::<libc::signalfd_siginfo>()];
        loop {
            // SAFETY: read(2) into a buffer of the size we pass.
            let n = unsafe {
                libc::read(
                    self.fd.native_handle(),
                    info.as_mut_ptr().cast(),
                    info.len(),
                )
            };
            if n != info.len() as isize {
                return any; // EAGAIN: nothing more pending
            }
            any = true;
        }
    }
}

impl FileDescriptorBased for ChildExits {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}

impl SynchronousMultiplexing for ChildExits {}
