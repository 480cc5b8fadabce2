//! What keeps clients from costing the capture anything: a listener that
//! serves at most `max_connections` at once (more are closed on arrival,
//! so none waits in memory), and a connection that fails a write the
//! client has not taken for [`WRITE_STALL`] and a connection idle (nothing
//! read or written) for [`IDLE`]. A stalled client is thus dropped, never
//! waited for; each holds at most hyper's bounded write buffer.

use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll, ready};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::{Instant, Sleep, sleep};

/// How long a write may wait for the client to take bytes.
pub const WRITE_STALL: Duration = Duration::from_secs(5);
/// How long a connection may do nothing: a request's headers arrive within
/// it, and the live stream writes at least once in it.
pub const IDLE: Duration = Duration::from_secs(20);

/// A TCP listener that admits a bounded number of guarded connections.
#[derive(Debug)]
pub struct GuardedListener {
    listener: TcpListener,
    slots: Arc<Semaphore>,
}

impl GuardedListener {
    pub fn new(listener: TcpListener, max_connections: usize) -> Self {
        GuardedListener {
            listener,
            slots: Arc::new(Semaphore::new(max_connections.max(1))),
        }
    }
}

impl axum::serve::Listener for GuardedListener {
    type Io = Guarded<TcpStream>;
    type Addr = std::net::SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        loop {
            let (stream, addr) = match self.listener.accept().await {
                Ok(accepted) => accepted,
                Err(e) => {
                    // Out of descriptors, mostly: wait rather than spin.
                    tracing::debug!(error = %e, "http: accept failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            };
            match self.slots.clone().try_acquire_owned() {
                Ok(permit) => {
                    let _ = stream.set_nodelay(true);
                    return (Guarded::new(stream, permit), addr);
                }
                // Full: closing it at once costs nothing to keep.
                Err(_) => drop(stream),
            }
        }
    }

    fn local_addr(&self) -> io::Result<Self::Addr> {
        self.listener.local_addr()
    }
}

/// A connection with stall and idle deadlines, holding its slot.
#[derive(Debug)]
pub struct Guarded<S> {
    inner: S,
    last_activity: Instant,
    /// Armed while a write waits for the client.
    write_stall: Option<Pin<Box<Sleep>>>,
    /// Fires at `last_activity + IDLE` (re-armed as it moves).
    idle: Pin<Box<Sleep>>,
    _slot: Option<OwnedSemaphorePermit>,
}

impl<S> Guarded<S> {
    fn new(inner: S, slot: OwnedSemaphorePermit) -> Self {
        Self::with_slot(inner, Some(slot))
    }

    fn with_slot(inner: S, slot: Option<OwnedSemaphorePermit>) -> Self {
        let now = Instant::now();
        Guarded {
            inner,
            last_activity: now,
            write_stall: None,
            idle: Box::pin(sleep(IDLE)),
            _slot: slot,
        }
    }

    fn active(&mut self) {
        self.last_activity = Instant::now();
    }

    /// Err once nothing has moved for [`IDLE`].
    fn check_idle(&mut self, cx: &mut Context<'_>) -> io::Result<()> {
        let deadline = self.last_activity + IDLE;
        if self.idle.deadline() != deadline {
            self.idle.as_mut().reset(deadline);
        }
        match self.idle.as_mut().poll(cx) {
            Poll::Ready(()) => Err(io::Error::new(
                io::ErrorKind::TimedOut,
                "http client idle too long",
            )),
            Poll::Pending => Ok(()),
        }
    }
}

use std::future::Future;

impl<S: AsyncRead + Unpin> AsyncRead for Guarded<S> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = &mut *self;
        match Pin::new(&mut this.inner).poll_read(cx, buf) {
            Poll::Ready(result) => {
                this.active();
                Poll::Ready(result)
            }
            Poll::Pending => {
                this.check_idle(cx)?;
                Poll::Pending
            }
        }
    }
}

impl<S: AsyncWrite + Unpin> Guarded<S> {
    /// Runs a write-side poll under the stall deadline.
    fn guard_write<T>(
        &mut self,
        cx: &mut Context<'_>,
        poll: impl FnOnce(Pin<&mut S>, &mut Context<'_>) -> Poll<io::Result<T>>,
    ) -> Poll<io::Result<T>> {
        match poll(Pin::new(&mut self.inner), cx) {
            Poll::Ready(result) => {
                self.write_stall = None;
                self.active();
                Poll::Ready(result)
            }
            Poll::Pending => {
                let stall = self
                    .write_stall
                    .get_or_insert_with(|| Box::pin(sleep(WRITE_STALL)));
                ready!(stall.as_mut().poll(cx));
                Poll::Ready(Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "http client stopped reading",
                )))
            }
        }
    }
}

impl<S: AsyncWrite + Unpin> AsyncWrite for Guarded<S> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        self.guard_write(cx, |inner, cx| inner.poll_write(cx, buf))
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        self.guard_write(cx, |inner, cx| inner.poll_write_vectored(cx, bufs))
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        self.guard_write(cx, |inner, cx| inner.poll_flush(cx))
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    #[tokio::test(start_paused = true)]
    async fn a_write_the_peer_never_takes_fails_after_the_stall_time() {
        // A 64-byte pipe nobody reads: the second write cannot complete.
        let (near, _far) = tokio::io::duplex(64);
        let mut conn = Guarded::with_slot(near, None);
        conn.write_all(&[0; 64]).await.unwrap();
        let started = Instant::now();
        let err = conn.write_all(&[0; 64]).await.unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::TimedOut);
        assert_eq!(started.elapsed(), WRITE_STALL);
    }

    #[tokio::test(start_paused = true)]
    async fn a_silent_peer_is_dropped_after_the_idle_time_and_traffic_keeps_it() {
        let (near, mut far) = tokio::io::duplex(64);
        let mut conn = Guarded::with_slot(near, None);
        let mut buf = [0u8; 8];
        tokio::time::sleep(IDLE / 2).await;
        far.write_all(b"GET").await.unwrap();
        assert_eq!(conn.read(&mut buf).await.unwrap(), 3);
        let started = Instant::now();
        let err = conn.read(&mut buf).await.unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::TimedOut);
        assert_eq!(started.elapsed(), IDLE);
    }

    #[tokio::test]
    async fn connections_beyond_the_limit_are_closed_on_arrival() {
        use axum::serve::Listener;
        let tcp = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = tcp.local_addr().unwrap();
        let mut listener = GuardedListener::new(tcp, 1);
        let _first = TcpStream::connect(addr).await.unwrap();
        let (held, _) = listener.accept().await;
        let mut second = TcpStream::connect(addr).await.unwrap();
        let mut third = TcpStream::connect(addr).await.unwrap();
        // The listener closes both extra connections while looking for a
        // free slot; the test stops it there.
        let accepting = tokio::spawn(async move {
            let _ = listener.accept().await;
        });
        let mut byte = [0u8; 1];
        assert_eq!(second.read(&mut byte).await.unwrap(), 0, "closed");
        assert_eq!(third.read(&mut byte).await.unwrap(), 0, "closed");
        accepting.abort();
        drop(held);
    }
}
