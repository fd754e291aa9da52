// The world's connection to a sean-together server (docs/wire-protocol.md): hello with the
// session's device token, announce, clock synchronisation, batched frames, goal_reached and
// answers; reconnection with backoff that resumes the session. It runs on background tasks and
// posts what it learns to Events, which Unity's main thread drains.
//
// Order on every (re)connection, and why:
//   hello -> welcome -> announce -> ping burst -> clock -> answers, goal_reached, frames.
// The server maps a client time with the clock report of *that* connection (offset 0 before
// one arrives), so nothing that carries a client time goes out before the report. Frames
// captured meanwhile, or while disconnected, wait in a bounded buffer.
using System;
using System.Collections.Concurrent;
using System.Collections.Generic;
using System.Diagnostics;
using System.IO;
using System.Net.WebSockets;
using System.Text;
using System.Threading;
using System.Threading.Tasks;
using SeanTogether.Protocol;

namespace SeanTogether
{
    public sealed class SessionClientOptions
    {
        /// <summary>ws://HOST:PORT/ws (an http:// URL or one without /ws is accepted too).</summary>
        public string ServerUrl = "ws://127.0.0.1:8000/ws";
        /// <summary>The session's device token: GET /api/sessions/{id}/credentials, world_token.</summary>
        public string Token;
        public string ClientName = "sean-together-unity-bridge/0.1";
        public List<StreamInfo> Streams = StreamInfo.Standard();
        /// <summary>Frames batches per second (each batch is one `frames` message).</summary>
        public double FlushHz = 20;
        public int MaxFramesPerMessage = 1000;
        /// <summary>Well under the server's 2 MiB message limit.</summary>
        public int MaxMessageChars = 1 << 20;
        /// <summary>Frames kept while disconnected (about 45 s of the standard streams).</summary>
        public int MaxBufferedFrames = 20000;
        public int ProbesPerBurst = 8;
        public double ProbeSpacingSeconds = 0.01;
        public double ResyncSeconds = 5;
        public double PongTimeoutSeconds = 2;
        /// <summary>A ping goes out whenever nothing else has been sent for this long (frames and
        /// clock bursts count). The server closes a world it has heard nothing from for its
        /// `client_timeout_s` (6 s by default) with 4410; the wire protocol asks for something
        /// at least every 2 s, so that a late ping on a busy frame is still well inside it.</summary>
        public double HeartbeatSeconds = DefaultHeartbeatSeconds;
        public const double DefaultHeartbeatSeconds = 2;
        /// <summary>A new burst this far from the current estimate means the server's clock
        /// changed (a restart with another time scale): start the drift fit afresh.</summary>
        public double ClockJumpMs = 20;
        public double ConnectTimeoutSeconds = 10;
        public double BackoffMinSeconds = 0.25;
        public double BackoffMaxSeconds = 5;
        /// <summary>Incoming messages larger than this close the connection (the server's own
        /// transport limit is 8 MiB).</summary>
        public int MaxIncomingBytes = 8 * 1024 * 1024;
        public int? RandomSeed;

        internal void Validate()
        {
            if (string.IsNullOrEmpty(Token)) throw new ArgumentException("the session's device token is required");
            if (Streams == null || Streams.Count == 0) throw new ArgumentException("announce at least one stream");
            if (!(FlushHz > 0)) throw new ArgumentException("FlushHz must be positive");
            if (!(HeartbeatSeconds > 0)) throw new ArgumentException("HeartbeatSeconds must be positive");
            if (MaxFramesPerMessage < 1 || MaxFramesPerMessage > WireProtocol.MaxFramesPerMessage)
                throw new ArgumentException("MaxFramesPerMessage must be 1-" + WireProtocol.MaxFramesPerMessage);
            if (MaxMessageChars > WireProtocol.MaxMessageBytes / 2)
                throw new ArgumentException("MaxMessageChars must stay well under the 2 MiB limit");
            if (ProbesPerBurst < 1) throw new ArgumentException("ProbesPerBurst must be at least 1");
        }

        /// <summary>ws[s]://HOST:PORT/ws from http[s]://HOST:PORT, ws[s]://HOST:PORT, with or without /ws.</summary>
        public static Uri WebSocketUri(string server)
        {
            if (string.IsNullOrEmpty(server)) throw new ArgumentException("no server URL");
            if (server.IndexOf("://", StringComparison.Ordinal) < 0) server = "ws://" + server;
            var uri = new Uri(server);
            string scheme;
            switch (uri.Scheme)
            {
                case "ws": case "http": scheme = "ws"; break;
                case "wss": case "https": scheme = "wss"; break;
                default: throw new ArgumentException("not a server URL: " + server);
            }
            string path = uri.AbsolutePath.TrimEnd('/');
            if (!path.EndsWith("/ws", StringComparison.Ordinal)) path += "/ws";
            return new UriBuilder(scheme, uri.Host, uri.Port, path).Uri;
        }
    }

    public abstract class SessionEvent { }

    /// <summary>The server accepted the hello. State is where the session stands (after a
    /// reconnect: possibly paused, with the open prompt).</summary>
    public sealed class ConnectedEvent : SessionEvent
    {
        public Welcome Welcome;
        public int Connections; // 1 for the first, 2 after the first reconnect, ...
    }

    public sealed class DisconnectedEvent : SessionEvent
    {
        public int? CloseCode;
        public string Reason;
        public double RetryInSeconds;
    }

    public sealed class ClockSyncedEvent : SessionEvent
    {
        public ClockEstimate Estimate;
        /// <summary>True when the burst disagreed with the previous estimate and the fit restarted.</summary>
        public bool Restarted;
    }

    /// <summary>A server message (every type except pong, which the client consumes).</summary>
    public sealed class MessageEvent : SessionEvent
    {
        public ServerMessage Message;
    }

    public sealed class WarningEvent : SessionEvent
    {
        public string Text;
    }

    /// <summary>The client will not reconnect: the session ended, the token was refused, another
    /// world client took over, or Stop was called.</summary>
    public sealed class StoppedEvent : SessionEvent
    {
        public string Reason;
        public int? CloseCode;
        public bool Fatal; // a misconfiguration the lab must fix (token, protocol version)
    }

    public sealed class SessionStats
    {
        public long FramesCaptured, FramesSent, FramesOverflowed, FramesLostInFlight;
        public int Connections, ClockBursts, ErrorsReceived;
        public int FramesBuffered;
    }

    public sealed class SessionClient : IDisposable
    {
        private readonly SessionClientOptions _options;
        private readonly Uri _uri;
        private readonly IClientClock _clock;
        private readonly FrameBatcher _batcher;
        private readonly EventQueue<SessionEvent> _events = new EventQueue<SessionEvent>();
        private readonly CancellationTokenSource _stop = new CancellationTokenSource();
        private readonly Random _rng;
        private readonly object _gate = new object();
        private Task _run;
        private volatile bool _stopRequested;

        // Guarded by _gate.
        private Connection _conn;
        private readonly ClockEstimator _estimator = new ClockEstimator();
        private ClockEstimate? _estimate;
        private readonly List<KeyValuePair<string, string>> _unacked = new List<KeyValuePair<string, string>>(); // prompt id -> answer JSON
        private PendingGoal _goal;
        private readonly HashSet<int> _goalsDone = new HashSet<int>();
        private bool _sessionEnded;
        private Welcome _lastWelcome;
        private long _pingId;
        private int _connections, _clockBursts, _errors;
        private long _framesSent, _framesLost;

        private sealed class PendingGoal
        {
            public int TaskIndex;
            public long T;
        }

        public SessionClient(SessionClientOptions options, IClientClock clock = null)
        {
            if (options == null) throw new ArgumentNullException("options");
            options.Validate();
            _options = options;
            _uri = SessionClientOptions.WebSocketUri(options.ServerUrl);
            _clock = clock ?? new MonotonicClock();
            _batcher = new FrameBatcher(options.Streams, options.MaxBufferedFrames);
            _rng = options.RandomSeed.HasValue ? new Random(options.RandomSeed.Value) : new Random();
        }

        public EventQueue<SessionEvent> Events { get { return _events; } }
        public IClientClock Clock { get { return _clock; } }
        public Uri ServerUri { get { return _uri; } }

        public bool IsConnected { get { var c = _conn; return c != null && c.Welcomed; } }
        /// <summary>Connected and this connection's clock report is out: frames flow.</summary>
        public bool IsStreaming { get { var c = _conn; return c != null && c.ClockReady; } }

        public ClockEstimate? CurrentEstimate { get { lock (_gate) return _estimate; } }
        public Welcome LastWelcome { get { lock (_gate) return _lastWelcome; } }

        public SessionStats Stats
        {
            get
            {
                lock (_gate)
                {
                    return new SessionStats
                    {
                        FramesCaptured = _batcher.Captured, FramesSent = _framesSent,
                        FramesOverflowed = _batcher.Overflowed, FramesLostInFlight = _framesLost,
                        FramesBuffered = _batcher.Buffered, Connections = _connections,
                        ClockBursts = _clockBursts, ErrorsReceived = _errors,
                    };
                }
            }
        }

        /// <summary>Connect in the background (and keep reconnecting until Stop or the session ends).</summary>
        public void Start()
        {
            lock (_gate)
            {
                if (_run != null) throw new InvalidOperationException("already started");
                // Task.Run: off Unity's main thread, and without its SynchronizationContext, so
                // no continuation ever waits for a frame of the game loop.
                _run = Task.Run(() => RunAsync());
            }
        }

        /// <summary>Send what is buffered, close the socket with 1000 and stop. Blocks up to timeout.</summary>
        public void Stop(TimeSpan timeout)
        {
            _stopRequested = true;
            Connection c;
            lock (_gate) c = _conn;
            if (c != null && c.Welcomed) c.Enqueue(new Outgoing { Close = true }, afterClock: false);
            else _stop.Cancel();
            Task run;
            lock (_gate) run = _run;
            if (run == null) return;
            try
            {
                if (!run.Wait(timeout))
                {
                    _stop.Cancel();
                    run.Wait(TimeSpan.FromSeconds(1));
                }
            }
            catch (AggregateException) { }
        }

        public void Dispose() { Stop(TimeSpan.FromSeconds(1)); }

        // ------------------------------------------------------------------ what the world sends

        /// <summary>Queue a frame captured at client time t (from Clock). Thread-safe.</summary>
        public long Capture(string stream, long t, FrameData data) { return _batcher.Capture(stream, t, data); }

        /// <summary>The robot reached the task's goal. Kept and sent again after a reconnect until
        /// the server ends the task (or says it cannot).</summary>
        public void GoalReached(int taskIndex, long t)
        {
            Connection c;
            lock (_gate)
            {
                if (_goalsDone.Contains(taskIndex) || (_goal != null && _goal.TaskIndex == taskIndex)) return;
                _goal = new PendingGoal { TaskIndex = taskIndex, T = t };
                c = _conn;
            }
            if (c != null && c.Welcomed) c.Enqueue(GoalItem(taskIndex, t), afterClock: true);
        }

        /// <summary>Answer a prompt. The answer is kept until answer_ack and sent again after a
        /// reconnect, so it is stored exactly once. A prompt is answered once: later calls for
        /// the same prompt are ignored.</summary>
        public void Answer(string promptId, IList<KeyValuePair<string, int>> ratings, long tappedAt)
        {
            string text = ClientMessages.Answer(promptId, ratings, tappedAt);
            Connection c;
            lock (_gate)
            {
                if (IndexOfUnacked(promptId) >= 0) return;
                _unacked.Add(new KeyValuePair<string, string>(promptId, text));
                c = _conn;
            }
            if (c != null && c.Welcomed) c.Enqueue(Text(text), afterClock: true);
        }

        /// <summary>An answer to this prompt was sent and not yet acknowledged.</summary>
        public bool IsAnswerPending(string promptId)
        {
            lock (_gate) return IndexOfUnacked(promptId) >= 0;
        }

        private int IndexOfUnacked(string promptId)
        {
            for (int k = 0; k < _unacked.Count; k++) if (_unacked[k].Key == promptId) return k;
            return -1;
        }

        // ------------------------------------------------------------------------ connection loop

        private sealed class Outgoing
        {
            public Func<string> Build;
            public Action Sent;
            public bool Close;
        }

        private static Outgoing Text(string text) { return new Outgoing { Build = () => text }; }

        private static Outgoing GoalItem(int taskIndex, long t)
        {
            return Text(ClientMessages.GoalReached(taskIndex, t));
        }

        private sealed class Connection
        {
            public ClientWebSocket Ws;
            public CancellationTokenSource Cts;
            public readonly ConcurrentQueue<Outgoing> Immediate = new ConcurrentQueue<Outgoing>();
            public readonly ConcurrentQueue<Outgoing> AfterClock = new ConcurrentQueue<Outgoing>();
            public readonly SemaphoreSlim Wake = new SemaphoreSlim(0);
            public readonly ConcurrentDictionary<long, TaskCompletionSource<ClockProbe>> Pongs =
                new ConcurrentDictionary<long, TaskCompletionSource<ClockProbe>>();
            public volatile bool Welcomed, ClockReady, Closing;
            /// <summary>The sender's time (seconds since the connection opened) and when it last
            /// sent something; both only used by the sender task.</summary>
            public readonly Stopwatch Clock = Stopwatch.StartNew();
            public double LastSent;
            public Task Sender, ClockSync;

            public void Enqueue(Outgoing item, bool afterClock)
            {
                (afterClock ? AfterClock : Immediate).Enqueue(item);
                Wake.Release();
            }
        }

        private struct Outcome
        {
            public bool Welcomed;
            public int? CloseCode;
            public string Reason;
        }

        private async Task RunAsync()
        {
            int attempt = 0;
            while (true)
            {
                Outcome outcome = await ConnectOnceAsync().ConfigureAwait(false);
                if (outcome.Welcomed) attempt = 0;
                bool ended;
                lock (_gate) ended = _sessionEnded;
                string stopReason = null;
                bool fatal = false;
                int code = outcome.CloseCode ?? 0;
                if (_stopRequested || _stop.IsCancellationRequested) stopReason = "stopped";
                else if (ended) stopReason = "session ended";
                else if (code == WireProtocol.CloseUnauthenticated) { stopReason = "the server refused the token (4401)"; fatal = true; }
                else if (code == WireProtocol.CloseForbidden) { stopReason = "the token does not grant the world role for this session (4403)"; fatal = true; }
                else if (code == WireProtocol.CloseUnsupportedVersion) { stopReason = "the server does not speak protocol version 1 (4400)"; fatal = true; }
                else if (code == WireProtocol.CloseReplaced) stopReason = "another world client took this session's connection (4409)";
                if (stopReason != null)
                {
                    _events.Post(new StoppedEvent { Reason = stopReason, CloseCode = outcome.CloseCode, Fatal = fatal });
                    return;
                }
                double delay;
                lock (_rng)
                {
                    double ceiling = Math.Min(_options.BackoffMaxSeconds, _options.BackoffMinSeconds * Math.Pow(2, Math.Min(attempt, 20)));
                    delay = ceiling * (0.5 + _rng.NextDouble()); // jitter: two bridges never retry in lockstep
                }
                attempt++;
                _events.Post(new DisconnectedEvent { CloseCode = outcome.CloseCode, Reason = outcome.Reason, RetryInSeconds = delay });
                try { await Task.Delay(TimeSpan.FromSeconds(delay), _stop.Token).ConfigureAwait(false); }
                catch (OperationCanceledException) { }
            }
        }

        private async Task<Outcome> ConnectOnceAsync()
        {
            var outcome = new Outcome();
            var c = new Connection { Ws = new ClientWebSocket(), Cts = CancellationTokenSource.CreateLinkedTokenSource(_stop.Token) };
            try
            {
                using (var connectTimeout = CancellationTokenSource.CreateLinkedTokenSource(c.Cts.Token))
                {
                    connectTimeout.CancelAfter(TimeSpan.FromSeconds(_options.ConnectTimeoutSeconds));
                    await c.Ws.ConnectAsync(_uri, connectTimeout.Token).ConfigureAwait(false);
                }
                lock (_gate) _conn = c;
                c.Enqueue(Text(ClientMessages.Hello("world", _options.Token, _options.ClientName)), afterClock: false);
                c.Sender = Task.Run(() => SendLoop(c));
                await ReceiveLoop(c, o => outcome = o).ConfigureAwait(false);
            }
            catch (OperationCanceledException) { outcome.Reason = _stop.IsCancellationRequested ? "stopped" : "timed out"; }
            catch (WebSocketException e) { outcome.Reason = Describe(e); }
            catch (IOException e) { outcome.Reason = e.Message; }
            catch (Exception e) { outcome.Reason = e.GetType().Name + ": " + e.Message; Warn("connection failed: " + e); }
            finally
            {
                outcome.Welcomed = c.Welcomed;
                if (c.Ws.CloseStatus.HasValue && !outcome.CloseCode.HasValue)
                {
                    outcome.CloseCode = (int)c.Ws.CloseStatus.Value;
                    outcome.Reason = c.Ws.CloseStatusDescription;
                }
                c.Cts.Cancel();
                foreach (var pending in c.Pongs.Values) pending.TrySetCanceled();
                await WaitQuietly(c.Sender).ConfigureAwait(false);
                await WaitQuietly(c.ClockSync).ConfigureAwait(false);
                lock (_gate) if (_conn == c) _conn = null;
                c.Ws.Dispose();
                c.Cts.Dispose();
            }
            return outcome;
        }

        private static async Task WaitQuietly(Task t)
        {
            if (t == null) return;
            try { await t.ConfigureAwait(false); } catch (Exception) { }
        }

        private static string Describe(WebSocketException e)
        {
            Exception inner = e.InnerException;
            return inner != null ? e.Message + " (" + inner.Message + ")" : e.Message;
        }

        private async Task ReceiveLoop(Connection c, Action<Outcome> setOutcome)
        {
            var buffer = new byte[64 * 1024];
            var message = new MemoryStream();
            while (true)
            {
                WebSocketReceiveResult r = await c.Ws.ReceiveAsync(new ArraySegment<byte>(buffer), c.Cts.Token).ConfigureAwait(false);
                if (r.MessageType == WebSocketMessageType.Close)
                {
                    setOutcome(new Outcome { CloseCode = r.CloseStatus.HasValue ? (int?)(int)r.CloseStatus.Value : null, Reason = r.CloseStatusDescription });
                    // Complete the closing handshake (unless we started it).
                    if (c.Ws.State == WebSocketState.CloseReceived)
                    {
                        try
                        {
                            using (var t = new CancellationTokenSource(TimeSpan.FromSeconds(2)))
                                await c.Ws.CloseOutputAsync(WebSocketCloseStatus.NormalClosure, "", t.Token).ConfigureAwait(false);
                        }
                        catch (Exception) { }
                    }
                    return;
                }
                message.Write(buffer, 0, r.Count);
                if (message.Length > _options.MaxIncomingBytes)
                {
                    Warn("a server message over " + _options.MaxIncomingBytes + " bytes: closing");
                    await c.Ws.CloseOutputAsync(WebSocketCloseStatus.MessageTooBig, "message too big", c.Cts.Token).ConfigureAwait(false);
                    return;
                }
                if (!r.EndOfMessage) continue;
                long received = _clock.NowNs(); // t3 of a pong: before any parsing
                string text = Encoding.UTF8.GetString(message.GetBuffer(), 0, (int)message.Length);
                message.SetLength(0);
                if (r.MessageType != WebSocketMessageType.Text) { Warn("ignored a binary message"); continue; }
                Handle(c, text, received);
            }
        }

        private async Task SendLoop(Connection c)
        {
            Stopwatch sw = c.Clock;
            double period = 1.0 / _options.FlushHz;
            double heartbeat = _options.HeartbeatSeconds;
            double nextFlush = 0;
            try
            {
                while (!c.Cts.IsCancellationRequested)
                {
                    // Woken by anything queued; else at the next flush or heartbeat, whichever is first.
                    double now = sw.Elapsed.TotalSeconds;
                    double due = c.Welcomed ? c.LastSent + heartbeat : now + heartbeat;
                    if (c.ClockReady) due = Math.Min(due, nextFlush);
                    await c.Wake.WaitAsync(TimeSpan.FromSeconds(Math.Max(0, due - now)), c.Cts.Token).ConfigureAwait(false);
                    Outgoing o;
                    while (c.Immediate.TryDequeue(out o))
                    {
                        if (o.Close) { await CloseGracefully(c).ConfigureAwait(false); return; }
                        await SendText(c, o).ConfigureAwait(false);
                    }
                    if (c.Welcomed && sw.Elapsed.TotalSeconds - c.LastSent >= heartbeat)
                    {
                        // Nothing sent for a while (no frames, between clock bursts): a ping, whose
                        // pong nobody waits for, so that the server knows the world is still here.
                        long id = Interlocked.Increment(ref _pingId);
                        await SendText(c, new Outgoing { Build = () => ClientMessages.Ping(id, _clock.NowNs()) }).ConfigureAwait(false);
                    }
                    if (!c.ClockReady) { nextFlush = Math.Max(nextFlush, sw.Elapsed.TotalSeconds); continue; }
                    while (c.AfterClock.TryDequeue(out o)) await SendText(c, o).ConfigureAwait(false);
                    if (sw.Elapsed.TotalSeconds >= nextFlush)
                    {
                        await FlushFrames(c).ConfigureAwait(false);
                        // On schedule, but never a burst of catch-up flushes after a stall.
                        nextFlush = Math.Max(nextFlush + period, sw.Elapsed.TotalSeconds);
                    }
                }
            }
            catch (OperationCanceledException) { }
            catch (Exception e)
            {
                if (!c.Cts.IsCancellationRequested) Warn("sending failed: " + e.Message);
            }
            finally
            {
                c.Cts.Cancel(); // a connection that cannot send is over: the receive loop ends too
            }
        }

        private async Task SendText(Connection c, Outgoing o)
        {
            byte[] bytes = Encoding.UTF8.GetBytes(o.Build());
            await c.Ws.SendAsync(new ArraySegment<byte>(bytes), WebSocketMessageType.Text, true, c.Cts.Token).ConfigureAwait(false);
            c.LastSent = c.Clock.Elapsed.TotalSeconds;
            if (o.Sent != null) o.Sent();
        }

        private async Task FlushFrames(Connection c)
        {
            while (true)
            {
                FrameBatch batch = _batcher.TakeBatch(_options.MaxFramesPerMessage, _options.MaxMessageChars);
                if (batch == null) return;
                try
                {
                    byte[] bytes = Encoding.UTF8.GetBytes(batch.Json);
                    await c.Ws.SendAsync(new ArraySegment<byte>(bytes), WebSocketMessageType.Text, true, c.Cts.Token).ConfigureAwait(false);
                    c.LastSent = c.Clock.Elapsed.TotalSeconds;
                    lock (_gate) _framesSent += batch.Count;
                }
                catch
                {
                    // Whether they arrived is unknown; sending them again could record them twice.
                    lock (_gate) _framesLost += batch.Count;
                    throw;
                }
            }
        }

        private async Task CloseGracefully(Connection c)
        {
            c.Closing = true;
            try
            {
                if (c.ClockReady)
                {
                    Outgoing o;
                    while (c.AfterClock.TryDequeue(out o)) await SendText(c, o).ConfigureAwait(false);
                    await FlushFrames(c).ConfigureAwait(false);
                }
                using (var t = new CancellationTokenSource(TimeSpan.FromSeconds(2)))
                    await c.Ws.CloseOutputAsync(WebSocketCloseStatus.NormalClosure, "client stopped", t.Token).ConfigureAwait(false);
            }
            catch (Exception e) { Warn("closing: " + e.Message); c.Cts.Cancel(); }
            // The receive loop ends when the server's close frame comes back.
        }

        // --------------------------------------------------------------------- incoming messages

        private void Handle(Connection c, string text, long received)
        {
            ServerMessage m;
            try { m = ServerMessage.Parse(text); }
            catch (ProtocolException e)
            {
                Warn("unreadable server message (" + e.Message + "): " + (text.Length > 200 ? text.Substring(0, 200) : text));
                return;
            }
            var pong = m as PongMessage;
            if (pong != null)
            {
                TaskCompletionSource<ClockProbe> waiting;
                if (c.Pongs.TryRemove(pong.Id, out waiting))
                    waiting.TrySetResult(new ClockProbe(pong.T0, pong.T1, pong.T2, received));
                return;
            }
            var welcome = m as Welcome;
            if (welcome != null) { OnWelcome(c, welcome); return; }
            Track(m);
            _events.Post(new MessageEvent { Message = m });
        }

        private void OnWelcome(Connection c, Welcome w)
        {
            if (c.Welcomed) { Warn("a second welcome on one connection: ignored"); return; }
            bool scaleChanged = w.TimeScale > 0 && w.TimeScale != _clock.TimeScale;
            if (scaleChanged) _clock.SetTimeScale(w.TimeScale); // docs/server.md, "Time scale"
            var resend = new List<string>();
            int connections;
            PendingGoal goal;
            lock (_gate)
            {
                if (scaleChanged) { _estimator.Reset(); _estimate = null; }
                _lastWelcome = w;
                connections = ++_connections;
                if (w.State.Phase == "ended") _sessionEnded = true;
                if (_goal != null && w.State.TaskIndex > _goal.TaskIndex) _goal = null; // that task is over
                goal = _goal;
                foreach (var a in _unacked) resend.Add(a.Value);
                c.Welcomed = true;
            }
            c.Enqueue(Text(ClientMessages.Announce(_options.Streams)), afterClock: false);
            // Unacknowledged answers go again: the server acknowledges a duplicate again
            // (duplicate: true) or says prompt_not_open, and either settles it.
            foreach (string a in resend) c.Enqueue(Text(a), afterClock: true);
            if (goal != null) c.Enqueue(GoalItem(goal.TaskIndex, goal.T), afterClock: true);
            c.ClockSync = Task.Run(() => ClockLoop(c));
            _events.Post(new ConnectedEvent { Welcome = w, Connections = connections });
        }

        private void Track(ServerMessage m)
        {
            lock (_gate)
            {
                var ack = m as AnswerAckMessage;
                if (ack != null) { RemoveUnacked(ack.PromptId); return; }
                var closed = m as PromptClosedMessage;
                if (closed != null)
                {
                    // Answered: the ack follows. Otherwise the answer can never be stored.
                    if (closed.Outcome != "answered") RemoveUnacked(closed.PromptId);
                    return;
                }
                var started = m as TaskStarted;
                if (started != null)
                {
                    if (_goal != null && started.TaskIndex > _goal.TaskIndex) _goal = null;
                    return;
                }
                var ended = m as TaskEndedMessage;
                if (ended != null)
                {
                    _goalsDone.Add(ended.TaskIndex);
                    if (_goal != null && _goal.TaskIndex == ended.TaskIndex) _goal = null;
                    return;
                }
                if (m is SessionEndedMessage) { _sessionEnded = true; return; }
                var error = m as ErrorMessage;
                if (error != null)
                {
                    _errors++;
                    if (error.Ref == "answer" && (error.Code == "prompt_not_open" || error.Code == "bad_ratings" ||
                        error.Code == "rating_out_of_range" || error.Code == "not_allowed_for_role" ||
                        error.Code == "session_not_running"))
                    {
                        // The error does not say which answer it refers to; none of these codes
                        // can turn into a stored answer by sending it again.
                        _unacked.Clear();
                    }
                    else if (error.Ref == "goal_reached" && (error.Code == "stale_task" || error.Code == "not_allowed_now" ||
                             error.Code == "session_not_running"))
                    {
                        _goal = null;
                    }
                }
            }
        }

        private void RemoveUnacked(string promptId)
        {
            int k = IndexOfUnacked(promptId);
            if (k >= 0) _unacked.RemoveAt(k);
        }

        // --------------------------------------------------------------------------- clock sync

        private async Task ClockLoop(Connection c)
        {
            CancellationToken token = c.Cts.Token;
            try
            {
                while (!token.IsCancellationRequested)
                {
                    var probes = new List<ClockProbe>();
                    for (int k = 0; k < _options.ProbesPerBurst; k++)
                    {
                        long id = Interlocked.Increment(ref _pingId);
                        var tcs = new TaskCompletionSource<ClockProbe>(TaskCreationOptions.RunContinuationsAsynchronously);
                        c.Pongs[id] = tcs;
                        // t0 is read by the sender just before the ping goes out.
                        c.Enqueue(new Outgoing { Build = () => ClientMessages.Ping(id, _clock.NowNs()) }, afterClock: false);
                        Task done = await Task.WhenAny(tcs.Task, Task.Delay(TimeSpan.FromSeconds(_options.PongTimeoutSeconds), token)).ConfigureAwait(false);
                        TaskCompletionSource<ClockProbe> ignored;
                        if (done == tcs.Task && tcs.Task.Status == TaskStatus.RanToCompletion) probes.Add(tcs.Task.Result);
                        else c.Pongs.TryRemove(id, out ignored);
                        token.ThrowIfCancellationRequested();
                        await Task.Delay(TimeSpan.FromSeconds(_options.ProbeSpacingSeconds), token).ConfigureAwait(false);
                    }
                    ClockEstimate? estimate = null;
                    bool restarted = false;
                    if (probes.Count > 0)
                    {
                        lock (_gate)
                        {
                            ClockProbe best = ClockEstimator.Best(probes) ?? probes[0];
                            if (_estimate.HasValue && best.Rtt >= 0)
                            {
                                long mid = best.MidpointTimes2 / 2;
                                double predicted = _estimate.Value.Offset + _estimate.Value.DriftPpm * 1e-6 * (mid - _estimate.Value.At);
                                double limit = Math.Max(_options.ClockJumpMs * 1e6, 2.0 * best.Rtt);
                                if (Math.Abs(best.Offset - predicted) > limit) { _estimator.Reset(); restarted = true; }
                            }
                            estimate = _estimator.AddBurst(probes);
                            _estimate = estimate;
                            if (estimate.HasValue) _clockBursts++;
                        }
                    }
                    if (estimate.HasValue)
                    {
                        ClockEstimate e = estimate.Value;
                        c.Enqueue(new Outgoing
                        {
                            Build = () => ClientMessages.Clock(e.Offset, Math.Max(0, e.Rtt), e.DriftPpm, e.At),
                            Sent = () => c.ClockReady = true, // from here on the server maps our times right
                        }, afterClock: false);
                        _events.Post(new ClockSyncedEvent { Estimate = e, Restarted = restarted });
                        await Task.Delay(TimeSpan.FromSeconds(_options.ResyncSeconds), token).ConfigureAwait(false);
                    }
                    else
                    {
                        Warn("no pong came back within " + _options.PongTimeoutSeconds + " s; trying again");
                        await Task.Delay(TimeSpan.FromSeconds(1), token).ConfigureAwait(false);
                    }
                }
            }
            catch (OperationCanceledException) { }
        }

        private void Warn(string text) { _events.Post(new WarningEvent { Text = text }); }
    }
}
