// The C# client against a real sean-together server, driven together with
// tests/test_unity_bridge.py. This program plays SEAN: it streams frames at VR rates from a clock
// given a deliberate offset and drift, answers prompts, and reports goal_reached. The Python side
// starts the session, restarts the server when asked (lines starting with '@' on stdout), resumes
// the rebuilt session, and afterwards checks the recording against frames.csv and taps.csv, which
// hold every frame's and tap's client time and true time.
//
//   connect, sync the clock      -> @ready                 (Python: start the session)
//   pause + prompt p0001, answer, ack, duplicate ack, resume
//                                -> @restart-me running    (Python: restart the server)
//   reconnect: rebuilt, paused   -> @reconnected phase=... (Python: resume it by REST)
//   next prompt: held open       -> @restart-me prompting  (Python: restart the server)
//   reconnect: the welcome has the open prompt; answer it, ack, resume
//   goal_reached (task 1), task 2 starts, goal_reached -> session_ended, the server closes
using System;
using System.Collections.Generic;
using System.Diagnostics;
using System.Globalization;
using System.IO;
using System.Text;
using System.Threading;
using SeanTogether.Protocol;

namespace SeanTogether.Tests
{
    /// <summary>The client's clock, deliberately off: client = true + offset + drift * elapsed.
    /// "True" is the MonotonicClock (wall-anchored, like the server's reference clock).</summary>
    public sealed class SkewedClock : IClientClock
    {
        private readonly MonotonicClock _true = new MonotonicClock();
        private readonly long _offset;
        private readonly double _driftPpm;
        private readonly long _start;

        public SkewedClock(long offsetNs, double driftPpm)
        {
            _offset = offsetNs;
            _driftPpm = driftPpm;
            _start = _true.NowNs();
        }

        public long TrueNow() { return _true.NowNs(); }
        public long FromTrue(long t) { return t + _offset + (long)(_driftPpm * 1e-6 * (t - _start)); }
        public long NowNs() { return FromTrue(_true.NowNs()); }
        public double TimeScale { get { return _true.TimeScale; } }
        public void SetTimeScale(double scale) { _true.SetTimeScale(scale); }
    }

    public sealed class LiveScenario
    {
        public const long ClockOffsetNs = 3217000000L; // the client runs 3.217 s ahead...
        public const double ClockDriftPpm = 40.0;       // ...and 40 ppm fast

        private readonly string _url, _token, _sessionId, _outDir;
        private readonly TestResults _results;
        private readonly SkewedClock _clock = new SkewedClock(ClockOffsetNs, ClockDriftPpm);
        private readonly double _timeoutScale;
        private SessionClient _client;

        private readonly object _logLock = new object();
        private readonly StringBuilder _frames = new StringBuilder("stream,seq,t_client,t_true\n");
        private readonly StringBuilder _taps = new StringBuilder("prompt_id,tapped_at,t_true\n");

        // Written by the main loop, read by the capture thread.
        private volatile bool _capturing;
        private volatile bool _done;

        // Main-loop state.
        private int _connections, _taskIndex = -1;
        private string _heldPrompt;
        private bool _holdNextPrompt, _restart1Asked, _restart2Asked, _firstAckSeen, _duplicateAckSeen;
        private bool _catchUpSeen, _sessionEnded, _stopped;
        private string _stopReason;
        private readonly Dictionary<string, double> _answerAt = new Dictionary<string, double>();
        private readonly HashSet<string> _answered = new HashSet<string>();
        private readonly HashSet<string> _acked = new HashSet<string>();
        private readonly List<string> _taskEnds = new List<string>();
        private double _goalAt = double.PositiveInfinity;
        private double _worstMappingMs;
        private int _syncs;
        private readonly Stopwatch _sw = Stopwatch.StartNew();

        public LiveScenario(string url, string token, string sessionId, string outDir, TestResults results)
        {
            _url = url; _token = token; _sessionId = sessionId; _outDir = outDir; _results = results;
            double scale;
            string env = Environment.GetEnvironmentVariable("SEAN_TOGETHER_TEST_TIMEOUT_SCALE");
            _timeoutScale = env != null && double.TryParse(env, NumberStyles.Float, CultureInfo.InvariantCulture, out scale) && scale > 0 ? scale : 1.0;
        }

        private double Now { get { return _sw.Elapsed.TotalSeconds; } }

        private void Expect(string name, bool condition, string detail)
        {
            _results.Record("Live." + name, condition ? null : new AssertionFailed(detail));
        }

        private static void Say(string line)
        {
            Console.WriteLine(line);
            Console.Out.Flush();
        }

        private SessionClient NewClient(string token, IClientClock clock = null)
        {
            return new SessionClient(new SessionClientOptions
            {
                ServerUrl = _url,
                Token = token,
                ClientName = "sean-together-unity-bridge-tests/0.1",
                FlushHz = 20,
                ResyncSeconds = 1.0, // many bursts in a short test: the drift fit gets to work
                BackoffMinSeconds = 0.2,
                BackoffMaxSeconds = 1.0,
                RandomSeed = 1,
            }, clock);
        }

        private T WaitFor<T>(SessionClient client, double seconds) where T : SessionEvent
        {
            DateTime deadline = DateTime.UtcNow.AddSeconds(seconds * _timeoutScale);
            SessionEvent e;
            while (DateTime.UtcNow < deadline)
            {
                if (client.Events.TryTake(out e, deadline - DateTime.UtcNow) && e is T) return (T)e;
            }
            return null;
        }

        // Before the session starts: a client that stops cleanly, a forged token, and a client
        // the main one will replace.
        private SessionClient SideClients()
        {
            SessionClient a = NewClient(_token);
            a.Start();
            Expect("a_world_client_connects", WaitFor<ConnectedEvent>(a, 15) != null, "no welcome");
            a.Stop(TimeSpan.FromSeconds(5 * _timeoutScale));
            StoppedEvent stopped = WaitFor<StoppedEvent>(a, 5);
            Expect("stop_closes_the_connection_cleanly", stopped != null && stopped.Reason == "stopped" && !stopped.Fatal,
                stopped == null ? "no stop" : stopped.Reason);

            SessionClient forged = NewClient(_token + "x");
            forged.Start();
            StoppedEvent refused = WaitFor<StoppedEvent>(forged, 15);
            Expect("a_forged_token_stops_the_client_for_good",
                refused != null && refused.Fatal && refused.CloseCode == WireProtocol.CloseUnauthenticated,
                refused == null ? "no stop" : refused.Reason + " (" + refused.CloseCode + ")");
            forged.Stop(TimeSpan.FromSeconds(1));

            SessionClient replaced = NewClient(_token);
            replaced.Start();
            Expect("a_second_world_client_connects", WaitFor<ConnectedEvent>(replaced, 15) != null, "no welcome");
            return replaced;
        }

        public void Run()
        {
            SessionClient replaced = SideClients();
            _client = NewClient(_token, _clock);
            var capture = new Thread(CaptureLoop) { IsBackground = true, Name = "capture" };
            capture.Start();
            _client.Start();

            double deadline = Now + 150 * _timeoutScale;
            // The main loop stands in for Unity's Update at 90 Hz: drain, then act on timers.
            while (!_stopped && Now < deadline)
            {
                _client.Events.Drain(Handle, 64);
                Act();
                Thread.Sleep(11);
            }
            _done = true;
            capture.Join();
            if (!_stopped) _client.Stop(TimeSpan.FromSeconds(2));

            StoppedEvent gone = WaitFor<StoppedEvent>(replaced, 5);
            Expect("a_replaced_client_stops", gone != null && gone.CloseCode == WireProtocol.CloseReplaced && !gone.Fatal,
                gone == null ? "no stop" : gone.Reason);
            replaced.Stop(TimeSpan.FromSeconds(1));

            SessionStats stats = _client.Stats;
            Say(string.Format(CultureInfo.InvariantCulture,
                "@stats captured={0} sent={1} lost_in_flight={2} overflowed={3} connections={4} clock_bursts={5} errors={6} worst_mapping_ms={7:F3}",
                stats.FramesCaptured, stats.FramesSent, stats.FramesLostInFlight, stats.FramesOverflowed, stats.Connections,
                stats.ClockBursts, stats.ErrorsReceived, _worstMappingMs));
            lock (_logLock)
            {
                File.WriteAllText(Path.Combine(_outDir, "frames.csv"), _frames.ToString());
                File.WriteAllText(Path.Combine(_outDir, "taps.csv"), _taps.ToString());
            }

            Expect("finished_before_the_deadline", _stopped, "still running after " + (150 * _timeoutScale) + " s");
            Expect("both_server_restarts_happened_as_planned", _restart1Asked && _restart2Asked, "running restart " + _restart1Asked + ", prompting restart " + _restart2Asked);
            Expect("stopped_because_the_session_ended", _stopReason == "session ended", "stop reason: " + _stopReason);
            Expect("session_ended_message_arrived", _sessionEnded, "no session_ended");
            Expect("three_connections_two_reconnects", stats.Connections == 3, "connections: " + stats.Connections);
            Expect("answers_acknowledged_once_each_then_as_duplicate", _firstAckSeen && _duplicateAckSeen, "first ack " + _firstAckSeen + ", duplicate ack " + _duplicateAckSeen);
            Expect("held_prompt_answered_after_the_restart", _heldPrompt != null && _acked.Contains(_heldPrompt), "held " + _heldPrompt + ", acked " + string.Join(" ", _acked));
            Expect("catch_up_task_started_after_reconnecting", _catchUpSeen, "no task_started with t after a reconnect");
            Expect("both_tasks_ended_at_their_goal", string.Join(",", _taskEnds) == "0:goal_reached,1:goal_reached", "task ends: " + string.Join(",", _taskEnds));
            Expect("clock_synchronised_repeatedly", _syncs >= 5, "clock syncs: " + _syncs);
            Expect("client_mapping_of_its_own_clock_within_2_ms", _worstMappingMs < 2.0,
                "worst |estimate(client now) - true now| = " + _worstMappingMs.ToString("F3", CultureInfo.InvariantCulture) + " ms");
            Expect("no_server_errors", stats.ErrorsReceived == 0, "errors: " + stats.ErrorsReceived);
            Expect("no_frames_dropped_for_a_full_buffer", stats.FramesOverflowed == 0, "overflowed: " + stats.FramesOverflowed);
        }

        // ---------------------------------------------------------------- the "main thread"

        private void Handle(SessionEvent e)
        {
            var connected = e as ConnectedEvent;
            if (connected != null) { OnConnected(connected.Welcome); return; }
            var synced = e as ClockSyncedEvent;
            if (synced != null)
            {
                _syncs++;
                // server = client + offset: the estimate, applied to the skewed clock's reading
                // now, must land on the true (server) time.
                long trueNow = _clock.TrueNow();
                double errMs = Math.Abs(synced.Estimate.ToServer(_clock.FromTrue(trueNow)) - trueNow) / 1e6;
                _worstMappingMs = Math.Max(_worstMappingMs, errMs);
                Say("@clock " + synced.Estimate + (synced.Restarted ? " (restarted)" : ""));
                if (_syncs == 1) Say("@ready"); // Python starts the session: frames can flow now
                return;
            }
            var disconnected = e as DisconnectedEvent;
            if (disconnected != null)
            {
                _capturing = false; // SEAN would go on; we stop so the test knows exactly what to expect
                Say("@disconnected code=" + (disconnected.CloseCode.HasValue ? disconnected.CloseCode.Value.ToString() : "-") + " reason=" + disconnected.Reason);
                return;
            }
            var warning = e as WarningEvent;
            if (warning != null) { Say("@warning " + warning.Text); return; }
            var stopped = e as StoppedEvent;
            if (stopped != null)
            {
                _stopped = true;
                _stopReason = stopped.Reason;
                Say("@stopped " + stopped.Reason);
                return;
            }
            var message = e as MessageEvent;
            if (message != null) OnMessage(message.Message);
        }

        private void OnConnected(Welcome w)
        {
            _connections++;
            Say("@connected n=" + _connections + " phase=" + w.State.Phase + " prompt=" + (w.State.Prompt != null ? w.State.Prompt.Id : "-"));
            if (_connections == 1)
            {
                Expect("welcome_names_the_session", w.SessionId == _sessionId && w.Role == "world", "session " + w.SessionId + ", role " + w.Role);
                Expect("welcome_before_start_is_idle_in_vr_mode", w.State.Phase == "idle" && w.State.Mode == "vr", w.State.Phase + " " + w.State.Mode);
                Expect("welcome_time_scale_is_one", w.TimeScale == 1.0, "time scale " + w.TimeScale);
                // Python starts the session once the world can stream (after its first clock report).
            }
            else if (_connections == 2)
            {
                Expect("first_reconnect_finds_the_session_stopped", w.State.IsPaused, "phase " + w.State.Phase);
                _capturing = false;
                _holdNextPrompt = true;
                Say("@reconnected phase=" + w.State.Phase);
            }
            else if (_connections == 3)
            {
                Expect("second_reconnect_welcome_carries_the_open_prompt",
                    w.State.Phase == "prompting" && w.State.Prompt != null && w.State.Prompt.Id == _heldPrompt,
                    "phase " + w.State.Phase + ", prompt " + (w.State.Prompt != null ? w.State.Prompt.Id : "none") + ", held " + _heldPrompt);
                Say("@reconnected phase=" + w.State.Phase);
            }
        }

        private void OnMessage(ServerMessage m)
        {
            Say("@message " + m.Type + Describe(m));
            var started = m as TaskStarted;
            if (started != null)
            {
                if (started.IsCatchUp)
                {
                    _catchUpSeen = true;
                    Expect("catch_up_is_the_current_task", started.TaskIndex == _taskIndex, "task " + started.TaskIndex + " vs " + _taskIndex);
                }
                else
                {
                    _taskIndex = started.TaskIndex;
                    CaptureTaskFrames(started);
                    _capturing = true;
                    if (started.TaskIndex == 1) _goalAt = Now + 0.6;
                }
                return;
            }
            var pause = m as PauseMessage;
            if (pause != null)
            {
                _capturing = false; // the simulation freezes
                if (pause.Prompt == null) return;
                PromptInfo p = pause.Prompt;
                Expect("prompt_" + p.Id + "_has_the_studys_three_questions",
                    p.Questions.Count == 3 && p.Questions[0].Id == "competence" && p.Questions[1].Id == "surprise" &&
                    p.Questions[2].Id == "intention" && p.Questions.TrueForAll(q => q.Anchors.Count == 5),
                    "questions " + string.Join(",", p.Questions.ConvertAll(q => q.Id)));
                if (_answered.Contains(p.Id) || _answerAt.ContainsKey(p.Id)) return;
                if (_holdNextPrompt && _heldPrompt == null)
                {
                    _heldPrompt = p.Id;
                    _restart2Asked = true;
                    Say("@restart-me prompting prompt=" + p.Id);
                    return;
                }
                _answerAt[p.Id] = Now + 0.3; // a participant's think time
                return;
            }
            var ack = m as AnswerAckMessage;
            if (ack != null)
            {
                // The server sends prompt_closed and resume first, then the ack (after its commit).
                if (!ack.Duplicate) _acked.Add(ack.PromptId);
                if (!_firstAckSeen && !ack.Duplicate)
                {
                    _firstAckSeen = true;
                    // Send the same answer again: recognised, acknowledged, not stored twice.
                    _client.Answer(ack.PromptId, Ratings(), _clock.NowNs());
                }
                else if (ack.Duplicate && _firstAckSeen && !_duplicateAckSeen)
                {
                    _duplicateAckSeen = true;
                    _restart1Asked = true;
                    Say("@restart-me running");
                }
                if (!ack.Duplicate && ack.PromptId == _heldPrompt) _goalAt = Now + 0.3;
                return;
            }
            if (m is ResumeMessage)
            {
                _capturing = _taskIndex >= 0;
                return;
            }
            var ended = m as TaskEndedMessage;
            if (ended != null)
            {
                _taskEnds.Add(ended.TaskIndex + ":" + ended.Reason);
                _capturing = false;
                return;
            }
            if (m is SessionEndedMessage) { _sessionEnded = true; _capturing = false; }
        }

        private void Act()
        {
            foreach (string id in new List<string>(_answerAt.Keys))
            {
                if (Now < _answerAt[id]) continue;
                _answerAt.Remove(id);
                _answered.Add(id);
                long trueTap = _clock.TrueNow();
                long tappedAt = _clock.FromTrue(trueTap);
                lock (_logLock) _taps.Append(id).Append(',').Append(tappedAt).Append(',').Append(trueTap).Append('\n');
                _client.Answer(id, Ratings(), tappedAt);
            }
            if (_restart2Asked && _heldPrompt != null && _connections >= 3 && !_answered.Contains(_heldPrompt) && !_answerAt.ContainsKey(_heldPrompt))
                _answerAt[_heldPrompt] = Now + 0.3; // the prompt came back with the welcome
            if (Now >= _goalAt)
            {
                _goalAt = double.PositiveInfinity;
                _client.GoalReached(_taskIndex, _clock.NowNs());
            }
        }

        private static List<KeyValuePair<string, int>> Ratings()
        {
            return new List<KeyValuePair<string, int>>
            {
                new KeyValuePair<string, int>("competence", 4), new KeyValuePair<string, int>("surprise", 2),
                new KeyValuePair<string, int>("intention", 5),
            };
        }

        private static string Describe(ServerMessage m)
        {
            var t = m as TaskStarted;
            if (t != null) return " task=" + t.TaskIndex + (t.IsCatchUp ? " catch-up t=" + t.T : "");
            var b = m as BehaviourMessage;
            if (b != null) return " " + b.Behaviour;
            var p = m as PauseMessage;
            if (p != null) return " " + p.Reason + (p.Prompt != null ? " " + p.Prompt.Id : "");
            var c = m as PromptClosedMessage;
            if (c != null) return " " + c.PromptId + " " + c.Outcome;
            var a = m as AnswerAckMessage;
            if (a != null) return " " + a.PromptId + (a.Duplicate ? " duplicate" : "");
            var e = m as TaskEndedMessage;
            if (e != null) return " task=" + e.TaskIndex + " " + e.Reason;
            var s = m as SessionEndedMessage;
            if (s != null) return " " + s.Reason;
            var err = m as ErrorMessage;
            if (err != null) return " " + err.Code + " (" + err.Ref + "): " + err.Message;
            return "";
        }

        // ------------------------------------------------------------------- the "sensors"

        private void Log(string stream, long seq, long t, long trueT)
        {
            lock (_logLock)
                _frames.Append(stream).Append(',').Append(seq).Append(',').Append(t).Append(',').Append(trueT).Append('\n');
        }

        private void CaptureFrame(string stream, FrameData data)
        {
            long trueT = _clock.TrueNow();
            long t = _clock.FromTrue(trueT);
            long seq = _client.Capture(stream, t, data);
            Log(stream, seq, t, trueT);
        }

        private void CaptureTaskFrames(TaskStarted task)
        {
            var cells = new sbyte[40 * 30];
            for (int k = 0; k < cells.Length; k++) cells[k] = (sbyte)(k % 7 == 0 ? 100 : 0);
            CaptureFrame("occupancy", FrameData.Occupancy(0.1, 40, 30, 0, 0, 0, cells));
            CaptureFrame("goal", FrameData.Goal(task.Goal.X, task.Goal.Y));
        }

        // Gaze at 120 Hz, the rest at 60 Hz, on a fixed schedule (not "sleep 8 ms", which drifts).
        private void CaptureLoop()
        {
            var sw = Stopwatch.StartNew();
            const double period = 1.0 / 120;
            var face = new float[FacialFeatures.Count];
            var agents = new PedestrianPose[3];
            for (long k = 0; !_done; k++)
            {
                double wait = k * period - sw.Elapsed.TotalSeconds;
                if (wait > 0) Thread.Sleep(TimeSpan.FromSeconds(wait));
                if (!_capturing) continue;
                double s = k * period;
                CaptureFrame("gaze", FrameData.Gaze(Math.Sin(s), 0.1 * Math.Cos(s), true));
                if (k % 2 != 0) continue;
                CaptureFrame("robot_pose", FrameData.RobotPose(2 + 0.7 * s, 2 + 0.1 * s, 0.3));
                CaptureFrame("participant_pose", FrameData.ParticipantPose(1.2 + 0.7 * s, 1.9 + 0.1 * s, 0.3, 0.3 + 0.2 * Math.Sin(s)));
                for (int a = 0; a < agents.Length; a++)
                    agents[a] = new PedestrianPose("agent#" + a, 5 + a - 0.2 * s, 4 + a, Math.PI);
                CaptureFrame("pedestrians", FrameData.Pedestrians(agents));
                for (int f = 0; f < face.Length; f++) face[f] = (float)(0.5 + 0.4 * Math.Sin(s + f));
                CaptureFrame("face", FrameData.Face(face, true, true));
            }
        }
    }
}
