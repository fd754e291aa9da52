// The heartbeat, live (tests/test_unity_bridge.py starts a server whose client timeout is 3.5 s):
// two world clients on two sessions, capturing nothing, for SECONDS. The one with the default
// heartbeat must stay on its first connection; the other sends something only every 5 s, as the
// clock bursts alone did before there was a heartbeat, and must be closed with 4410 (so the test
// would fail with that interval).
//   SeanTogether.Tests.exe --quiet WS_URL SECONDS TOKEN TOKEN_OF_THE_5_S_CLIENT
using System;
using System.Collections.Generic;
using System.Diagnostics;
using System.Globalization;
using System.Threading;
using SeanTogether.Protocol;

namespace SeanTogether.Tests
{
    public static class QuietWorld
    {
        private const double OldIntervalSeconds = 5; // ResyncSeconds: the clock bursts

        public static void Run(string url, double seconds, string token, string slowToken, TestResults results)
        {
            var steady = new Watched(url, token, SessionClientOptions.DefaultHeartbeatSeconds);
            var slow = new Watched(url, slowToken, OldIntervalSeconds);
            var sw = Stopwatch.StartNew();
            while (sw.Elapsed.TotalSeconds < seconds)
            {
                steady.Drain();
                slow.Drain();
                Thread.Sleep(20);
            }
            steady.Client.Stop(TimeSpan.FromSeconds(2));
            slow.Client.Stop(TimeSpan.FromSeconds(2));
            Console.WriteLine("@quiet default: " + steady + "; every 5 s: " + slow);
            results.Record("Quiet.the_default_heartbeat_keeps_a_quiet_world_on_its_connection",
                steady.Connections == 1 && steady.Closes.Count == 0 ? null : new AssertionFailed(steady.ToString()));
            results.Record("Quiet.a_world_silent_for_5_s_is_closed_for_silence",
                slow.Closes.Contains(WireProtocol.CloseSilent) ? null : new AssertionFailed(slow.ToString()));
        }

        private sealed class Watched
        {
            public readonly SessionClient Client;
            public readonly List<int?> Closes = new List<int?>();
            public int Connections;

            public Watched(string url, string token, double heartbeatSeconds)
            {
                Client = new SessionClient(new SessionClientOptions
                {
                    ServerUrl = url,
                    Token = token,
                    ClientName = "sean-together-unity-bridge-tests/0.1",
                    HeartbeatSeconds = heartbeatSeconds,
                    BackoffMinSeconds = 0.2,
                    BackoffMaxSeconds = 1.0,
                    RandomSeed = 1,
                });
                Client.Start();
            }

            public void Drain()
            {
                Client.Events.Drain(e =>
                {
                    var connected = e as ConnectedEvent;
                    if (connected != null) Connections = connected.Connections;
                    var gone = e as DisconnectedEvent;
                    if (gone != null) Closes.Add(gone.CloseCode);
                });
            }

            public override string ToString()
            {
                var codes = new List<string>();
                foreach (int? code in Closes) codes.Add(code.HasValue ? code.Value.ToString(CultureInfo.InvariantCulture) : "-");
                return "connections=" + Connections + " closes=[" + string.Join(",", codes) + "]";
            }
        }
    }
}
