using System;
using System.Collections.Generic;
using System.Threading;
using SeanTogether.Json;
using SeanTogether.Protocol;

namespace SeanTogether.Tests
{
    [TestFixture]
    public sealed class ClockSyncTests
    {
        // The probe a client sees when server = client + offset (+ drift since epoch), over a
        // network with the given one-way delays (up: client to server).
        private static ClockProbe Probe(long serverT1, long up, long down, long serverWork, long offset, double driftPpm, long epoch)
        {
            Func<long, long> toClient = s => s - offset - (long)(driftPpm * 1e-6 * (s - epoch));
            long t1 = serverT1, t2 = serverT1 + serverWork;
            return new ClockProbe(toClient(t1 - up), t1, t2, toClient(t2 + down));
        }

        [Test]
        public void A_single_probe_gives_the_midpoint_offset()
        {
            var p = new ClockProbe(1000, 5500, 5600, 2100);
            Check.Equal(1000L, p.Rtt, "rtt");
            Check.Near(4000, p.Offset, 0, "offset");
            ClockEstimate e = new ClockEstimator().AddBurst(new[] { p }).Value;
            Check.Equal(4000L, e.Offset, "offset");
            Check.Equal(1550L, e.At, "at is the client midpoint");
            Check.Equal(9550L, e.ToServer(5550), "to server");
        }

        [Test]
        public void The_fastest_probe_of_a_burst_wins_over_delay_spikes()
        {
            long epoch = 1765600000000000000L, offset = 3217000000L;
            var burst = new List<ClockProbe>
            {
                Probe(epoch, 150000000, 200000, 50000, offset, 0, epoch),            // 150 ms spike up
                Probe(epoch + 10000000, 200000, 250000, 50000, offset, 0, epoch),     // clean
                Probe(epoch + 20000000, 300000, 90000000, 50000, offset, 0, epoch),   // 90 ms spike down
            };
            ClockEstimate e = new ClockEstimator().AddBurst(burst).Value;
            Check.Near(offset, e.Offset, 30000, "offset within half the asymmetry of the clean probe");
            Check.Equal(450000L, e.Rtt, "the clean probe's round trip");
        }

        [Test]
        public void Probes_with_a_negative_round_trip_are_ignored()
        {
            var est = new ClockEstimator();
            Check.True(est.AddBurst(new[] { new ClockProbe(100, 50, 60, 90) }) == null, "only a negative probe");
            Check.Equal(0, est.BurstCount, "nothing kept");
        }

        [Test]
        public void Drift_is_tracked_by_the_least_squares_line_like_the_python_estimator()
        {
            long epoch = 1765600000000000000L, offset = -3217000000L;
            const double drift = 50.0; // ppm: the client runs slow
            var est = new ClockEstimator();
            var rng = new Random(3);
            ClockEstimate e = default(ClockEstimate);
            for (int b = 0; b < 20; b++)
            {
                long at = epoch + b * 2000000000L;
                var burst = new List<ClockProbe>();
                for (int k = 0; k < 8; k++)
                {
                    bool spike = rng.NextDouble() < 0.1;
                    long up = 150000 + rng.Next(0, 40000) + (spike ? 200000000 : 0);
                    long down = 150000 + rng.Next(0, 40000);
                    burst.Add(Probe(at + k * 20000000L, up, down, 30000, offset, drift, epoch));
                }
                e = est.AddBurst(burst).Value;
            }
            Check.Equal(12, est.BurstCount, "12 bursts kept");
            Check.Near(drift, e.DriftPpm, 2.0, "drift (ppm)");
            // A capture time 10 s after the last burst maps to within 0.1 ms.
            long serverTruth = epoch + 19 * 2000000000L + 10000000000L;
            long clientTime = serverTruth - offset - (long)(drift * 1e-6 * (serverTruth - epoch));
            Check.Near(serverTruth, e.ToServer(clientTime), 100000, "mapped capture time (ns)");
        }

        [Test]
        public void No_drift_is_fitted_over_less_than_two_seconds()
        {
            var est = new ClockEstimator();
            ClockEstimate? e = null;
            for (int b = 0; b < 5; b++)
                e = est.AddBurst(new[] { new ClockProbe(b * 100000000L, b * 100000000L + 1000 + b * 100, b * 100000000L + 1100 + b * 100, b * 100000000L + 2000) });
            Check.Near(0, e.Value.DriftPpm, 0, "drift");
            Check.Equal(450L, e.Value.Offset, "the latest burst's offset");
        }

        [Test]
        public void The_monotonic_clock_is_epoch_based_and_follows_the_time_scale_without_a_jump()
        {
            var clock = new MonotonicClock();
            long wall = (DateTime.UtcNow.Ticks - 621355968000000000L) * 100;
            long a = clock.NowNs();
            Check.Near(wall, a, 50e6, "epoch nanoseconds near the wall clock");
            Thread.Sleep(20);
            clock.SetTimeScale(10);
            long b = clock.NowNs();
            Check.True(b >= a, "no step back");
            Thread.Sleep(50);
            long c = clock.NowNs();
            Check.True(c - b >= 400000000L, "ten times faster: " + (c - b));
            Check.Equal(1000000000L, MonotonicClock.TicksToNs(System.Diagnostics.Stopwatch.Frequency), "one second of ticks");
            Check.Equal(long.MaxValue / 1000000000L * 1000000000L,
                MonotonicClock.TicksToNs(System.Diagnostics.Stopwatch.Frequency * (long.MaxValue / 1000000000L)), "no overflow in long sessions");
        }

        [Test]
        public void Sdk_timestamps_keep_their_spacing_and_take_the_smallest_read_delay()
        {
            var m = new SdkClockMapper(1000000L);
            long baseClient = 1765600000000000000L;
            // SDK ms 1000.. read 3-9 ms later; the minimum delay (3 ms) becomes the offset.
            long first = m.Map(1000, baseClient + 9000000);
            long second = m.Map(1008, baseClient + 8000000 + 3000000);
            long third = m.Map(1016, baseClient + 16000000 + 5000000);
            Check.Equal(baseClient + 8000000 + 3000000, second, "the best read so far");
            Check.Equal(8000000L, third - second, "SDK spacing is kept");
            Check.Equal(baseClient + 9000000, first, "first sample: its own read delay");
            long restarted = m.Map(5, baseClient + 30000000);
            Check.Equal(baseClient + 30000000, restarted, "an SDK clock that went back starts afresh");
        }
    }

    [TestFixture]
    public sealed class FrameBatcherTests
    {
        private static FrameBatcher Batcher(int max = 1000)
        {
            return new FrameBatcher(StreamInfo.Standard(), max);
        }

        [Test]
        public void Sequence_numbers_count_per_stream_from_zero()
        {
            FrameBatcher b = Batcher();
            Check.Equal(0L, b.Capture("robot_pose", 10, FrameData.RobotPose(1, 2, 3)), "robot 0");
            Check.Equal(0L, b.Capture("gaze", 11, FrameData.Gaze(0, 0, true)), "gaze 0");
            Check.Equal(1L, b.Capture("robot_pose", 12, FrameData.RobotPose(1, 2, 3)), "robot 1");
            FrameBatch batch = b.TakeBatch(1000, 1 << 20);
            JsonObject o = JsonParser.Parse(batch.Json).AsObject();
            Check.Equal("frames", o["type"].AsString(), "type");
            IList<JsonValue> frames = o["frames"].AsArray();
            Check.Equal(3, frames.Count, "three frames");
            Check.Equal(12L, frames[2].AsObject()["t"].AsLong(), "capture time");
            Check.Equal(1L, frames[2].AsObject()["seq"].AsLong(), "seq");
            Check.Near(2, frames[0].AsObject()["data"].AsObject()["y"].AsDouble(), 0, "data");
            Check.True(b.TakeBatch(1000, 1 << 20) == null, "empty");
        }

        [Test]
        public void Unannounced_streams_and_wrong_kinds_are_caller_bugs()
        {
            FrameBatcher b = Batcher();
            Check.Throws<ArgumentException>(() => b.Capture("lidar", 0, FrameData.RobotPose(0, 0, 0)), "unannounced");
            Check.Throws<ArgumentException>(() => b.Capture("gaze", 0, FrameData.RobotPose(0, 0, 0)), "wrong kind");
            Check.Throws<ArgumentException>(() => b.Capture("gaze", 0, default(FrameData)), "empty data");
        }

        [Test]
        public void Batches_respect_the_frame_and_size_limits_in_order()
        {
            FrameBatcher b = Batcher(100000);
            var face = new float[73];
            for (int k = 0; k < 2500; k++) b.Capture("face", k, FrameData.Face(face, true, true));
            var sizes = new List<int>();
            long expected = 0;
            FrameBatch batch;
            while ((batch = b.TakeBatch(1000, 200000)) != null)
            {
                sizes.Add(batch.Count);
                Check.True(batch.Json.Length < 200000 + 200, "size " + batch.Json.Length);
                foreach (JsonValue f in JsonParser.Parse(batch.Json).AsObject()["frames"].AsArray())
                    Check.Equal(expected++, f.AsObject()["seq"].AsLong(), "in order");
            }
            Check.Equal(2500L, expected, "all taken");
            Check.True(sizes.Count >= 3 && sizes.TrueForAll(n => n <= 1000), "limits: " + string.Join(",", sizes));
        }

        [Test]
        public void A_full_buffer_drops_the_oldest_frames_and_counts_them()
        {
            FrameBatcher b = Batcher(10);
            for (int k = 0; k < 25; k++) b.Capture("gaze", k, FrameData.Gaze(0, 0, true));
            Check.Equal(15L, b.Overflowed, "dropped");
            IList<JsonValue> frames = JsonParser.Parse(b.TakeBatch(1000, 1 << 20).Json).AsObject()["frames"].AsArray();
            Check.Equal(15L, frames[0].AsObject()["seq"].AsLong(), "the newest ten remain; the gap shows in seq");
        }

        [Test]
        public void Capturing_from_many_threads_loses_nothing()
        {
            FrameBatcher b = Batcher(1000000);
            var threads = new List<Thread>();
            foreach (string stream in new[] { "robot_pose", "gaze", "face", "pedestrians" })
            {
                string s = stream;
                threads.Add(new Thread(() =>
                {
                    for (int k = 0; k < 5000; k++)
                    {
                        FrameData d = s == "robot_pose" ? FrameData.RobotPose(k, 0, 0) : s == "gaze" ? FrameData.Gaze(0, 0, true)
                            : s == "face" ? FrameData.Face(new float[73], true, false) : FrameData.Pedestrians(new PedestrianPose[0]);
                        b.Capture(s, k, d);
                    }
                }));
            }
            threads.ForEach(t => t.Start());
            threads.ForEach(t => t.Join());
            var seqs = new Dictionary<string, List<long>>();
            FrameBatch batch;
            while ((batch = b.TakeBatch(2000, 1 << 20)) != null)
                foreach (JsonValue f in JsonParser.Parse(batch.Json).AsObject()["frames"].AsArray())
                {
                    string s = f.AsObject()["stream"].AsString();
                    if (!seqs.ContainsKey(s)) seqs[s] = new List<long>();
                    seqs[s].Add(f.AsObject()["seq"].AsLong());
                }
            foreach (KeyValuePair<string, List<long>> kv in seqs)
            {
                Check.Equal(5000, kv.Value.Count, kv.Key + " count");
                for (int k = 0; k < kv.Value.Count; k++) Check.Equal((long)k, kv.Value[k], kv.Key + " seq order");
            }
        }
    }

    [TestFixture]
    public sealed class EventQueueTests
    {
        [Test]
        public void Items_posted_on_other_threads_arrive_in_order_on_the_draining_thread()
        {
            var q = new EventQueue<int>();
            var producer = new Thread(() => { for (int k = 0; k < 10000; k++) q.Post(k); });
            producer.Start();
            var got = new List<int>();
            var deadline = DateTime.UtcNow.AddSeconds(10);
            while (got.Count < 10000 && DateTime.UtcNow < deadline) q.Drain(got.Add, 64);
            producer.Join();
            Check.Equal(10000, got.Count, "all items");
            for (int k = 0; k < got.Count; k++) Check.Equal(k, got[k], "order");
            int item;
            Check.True(!q.TryTake(out item, TimeSpan.FromMilliseconds(20)), "empty: times out");
            new Thread(() => { Thread.Sleep(30); q.Post(42); }).Start();
            Check.True(q.TryTake(out item, TimeSpan.FromSeconds(5)) && item == 42, "wakes for a late item");
        }

        [Test]
        public void Drain_takes_at_most_the_limit_per_call()
        {
            var q = new EventQueue<string>();
            for (int k = 0; k < 100; k++) q.Post("e" + k);
            Check.Equal(64, q.Drain(_ => { }, 64), "bounded");
            Check.Equal(36, q.Drain(_ => { }, 64), "the rest next frame");
        }
    }

    [TestFixture]
    public sealed class MapFrameTests
    {
        private const double Eps = 1e-9;

        [Test]
        public void Unity_axes_map_to_ros_flu()
        {
            MapFrame f = MapFrame.UnityWorld;
            MapPose p = f.ToMap(new Vec3(2, 5, 3), Quat.Identity);
            Check.Near(3, p.X, Eps, "map x = unity z");
            Check.Near(-2, p.Y, Eps, "map y = -unity x");
            Check.Near(0, p.Yaw, Eps, "facing +z is yaw 0");
            // Unity's +90 degrees about y turns clockwise seen from above: map yaw -pi/2.
            Check.Near(-Math.PI / 2, f.ToMap(new Vec3(0, 0, 0), Quat.AboutUp(90)).Yaw, Eps, "turn right");
            Check.Near(Math.PI / 2, f.ToMap(new Vec3(0, 0, 0), Quat.AboutUp(-90)).Yaw, Eps, "turn left is CCW");
            Check.Near(Math.PI, Math.Abs(f.ToMap(new Vec3(0, 0, 0), Quat.AboutUp(180)).Yaw), 1e-6, "turn around");
        }

        [Test]
        public void A_map_origin_shifts_and_rotates_the_frame()
        {
            // The map's origin sits at Unity (10, 0, -4), its +x along Unity +x (rotated +90).
            var f = new MapFrame(new Vec3(10, 0, -4), Quat.AboutUp(90));
            MapPose p = f.ToMap(new Vec3(12, 0, -4), Quat.AboutUp(90));
            Check.Near(2, p.X, Eps, "2 m along the origin's forward");
            Check.Near(0, p.Y, Eps, "y");
            Check.Near(0, p.Yaw, Eps, "facing along map +x");
        }

        [Test]
        public void To_unity_inverts_to_map()
        {
            var f = new MapFrame(new Vec3(1.5, 0, 2), Quat.AboutUp(30));
            var rng = new Random(5);
            for (int k = 0; k < 200; k++)
            {
                var pose = new MapPose(rng.NextDouble() * 30 - 5, rng.NextDouble() * 20 - 5, rng.NextDouble() * 6.2 - 3.1);
                Vec3 position;
                Quat rotation;
                f.ToUnity(pose, out position, out rotation);
                MapPose back = f.ToMap(position, rotation);
                Check.Near(pose.X, back.X, 1e-9, "x");
                Check.Near(pose.Y, back.Y, 1e-9, "y");
                Check.Near(0, MapFrame.WrapAngle(pose.Yaw - back.Yaw), 1e-9, "yaw");
            }
        }

        [Test]
        public void Head_yaw_survives_looking_down_and_gaze_flips_the_sdk_x()
        {
            MapFrame f = MapFrame.UnityWorld;
            // Facing Unity +x (map yaw -pi/2), pitched 90 degrees down.
            Quat down = Quat.AboutUp(90) * new Quat(Math.Sin(Math.PI / 4), 0, 0, Math.Cos(Math.PI / 4));
            Check.Near(-Math.PI / 2, f.HeadYaw(down), 1e-6, "heading from the top of the head");
            // SRanipal's +x is the wearer's left (right-handed frame): map yaw +pi/2 for a head facing map +x.
            double yaw, pitch;
            f.SdkGazeToMap(1, 0, 0, Quat.Identity, out yaw, out pitch);
            Check.Near(Math.PI / 2, yaw, 1e-9, "SDK +x is left");
            f.SdkGazeToMap(0, Math.Sin(0.3), Math.Cos(0.3), Quat.AboutUp(90), out yaw, out pitch);
            Check.Near(-Math.PI / 2, yaw, 1e-9, "head turned right");
            Check.Near(0.3, pitch, 1e-9, "pitch up");
        }

        [Test]
        public void Angles_wrap_into_minus_pi_to_pi()
        {
            Check.Near(0.5, MapFrame.WrapAngle(0.5 + 4 * Math.PI), 1e-9, "+2 turns");
            Check.Near(Math.PI, MapFrame.WrapAngle(-Math.PI), 1e-12, "-pi becomes pi");
            Check.Near(-Math.PI + 0.1, MapFrame.WrapAngle(Math.PI + 0.1), 1e-9, "past pi");
        }
    }

    [TestFixture]
    public sealed class OptionsTests
    {
        [Test]
        public void Server_urls_become_websocket_uris()
        {
            Check.Equal("ws://127.0.0.1:8000/ws", SessionClientOptions.WebSocketUri("http://127.0.0.1:8000").ToString(), "http");
            Check.Equal("ws://10.0.0.5:8000/ws", SessionClientOptions.WebSocketUri("10.0.0.5:8000").ToString(), "bare");
            Uri secure = SessionClientOptions.WebSocketUri("https://lab.example/ws/");
            Check.True(secure.Scheme == "wss" && secure.Port == 443 && secure.AbsolutePath == "/ws", "https: " + secure);
            Check.Equal("ws://h:1/prefix/ws", SessionClientOptions.WebSocketUri("ws://h:1/prefix").ToString(), "prefix");
            Check.Throws<ArgumentException>(() => SessionClientOptions.WebSocketUri("ftp://h"), "ftp");
        }

        [Test]
        public void A_client_without_a_token_is_refused_at_once()
        {
            Check.Throws<ArgumentException>(() => new SessionClient(new SessionClientOptions { Token = "" }), "no token");
            Check.Throws<ArgumentException>(() => new SessionClient(new SessionClientOptions { Token = "t", MaxFramesPerMessage = 2001 }), "2001 frames");
        }
    }
}
