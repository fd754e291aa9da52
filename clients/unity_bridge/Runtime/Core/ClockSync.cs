// Clock offset estimation against the server, as Lab Streaming Layer does it; a port of
// protocol/clocksync.py (the phone page and the simulator use the same algorithm).
//
// Bursts of pings; each pong gives t0 (client send), t1 (server receive), t2 (server send) and
// t3 (client receive). Per burst the probe with the smallest round trip wins (delay spikes only
// lengthen a round trip, so they lose); its offset is ((t1 - t0) + (t2 - t3)) / 2, with
// server = client + offset. A least-squares line through the recent bursts' offsets against
// client time tracks drift.
using System;
using System.Collections.Generic;

namespace SeanTogether.Protocol
{
    public struct ClockProbe
    {
        public long T0, T1, T2, T3;

        public ClockProbe(long t0, long t1, long t2, long t3) { T0 = t0; T1 = t1; T2 = t2; T3 = t3; }

        public long Rtt { get { return (T3 - T0) - (T2 - T1); } }

        /// <summary>Exact in integers, then halved: ((t1 - t0) + (t2 - t3)) / 2.</summary>
        public double Offset { get { return ((T1 - T0) + (T2 - T3)) / 2.0; } }

        /// <summary>Twice the client-time midpoint, kept as an integer so no precision is lost.</summary>
        public long MidpointTimes2 { get { return T0 + T3; } }
    }

    /// <summary>server_time = client_time + Offset + DriftPpm * 1e-6 * (client_time - At).</summary>
    public struct ClockEstimate
    {
        public long Offset;   // ns, valid at client time At
        public long At;       // client clock (ns)
        public long Rtt;      // the best round trip of the latest burst (ns)
        public double DriftPpm;

        public long ToServer(long clientTime)
        {
            return clientTime + Offset + (long)Math.Round(DriftPpm * 1e-6 * (clientTime - At));
        }

        public override string ToString()
        {
            return string.Format(System.Globalization.CultureInfo.InvariantCulture,
                "offset {0:F3} ms, rtt {1:F3} ms, drift {2:F2} ppm", Offset / 1e6, Rtt / 1e6, DriftPpm);
        }
    }

    public sealed class ClockEstimator
    {
        private readonly int _burstsKept;
        private readonly long _minSpanNs;
        private readonly List<ClockProbe> _bursts = new List<ClockProbe>(); // best probe per burst, oldest first

        /// <param name="burstsKept">bursts in the drift fit (12, as protocol/clocksync.py)</param>
        /// <param name="minSpanNs">fit drift only over at least this much client time</param>
        public ClockEstimator(int burstsKept = 12, long minSpanNs = 2000000000L)
        {
            if (burstsKept < 1) throw new ArgumentOutOfRangeException("burstsKept");
            _burstsKept = burstsKept;
            _minSpanNs = minSpanNs;
        }

        public int BurstCount { get { return _bursts.Count; } }

        public void Reset() { _bursts.Clear(); }

        /// <summary>Best (smallest round trip) probe of a burst; probes with a negative round trip
        /// (a clock that stepped back mid-probe) are ignored. Null when none is usable.</summary>
        public static ClockProbe? Best(IList<ClockProbe> probes)
        {
            ClockProbe? best = null;
            if (probes == null) return null;
            foreach (ClockProbe p in probes)
            {
                if (p.Rtt < 0) continue;
                if (best == null || p.Rtt < best.Value.Rtt) best = p;
            }
            return best;
        }

        /// <summary>Take one burst's probes; return the new estimate (the previous one if the
        /// burst had no usable probe; null if there has never been one).</summary>
        public ClockEstimate? AddBurst(IList<ClockProbe> probes)
        {
            ClockProbe? best = Best(probes);
            if (best == null) return Estimate();
            _bursts.Add(best.Value);
            if (_bursts.Count > _burstsKept) _bursts.RemoveAt(0);
            return Estimate();
        }

        public ClockEstimate? Estimate()
        {
            if (_bursts.Count == 0) return null;
            ClockProbe latest = _bursts[_bursts.Count - 1];
            long baseMid2 = _bursts[0].MidpointTimes2;
            int n = _bursts.Count;
            // x relative to the oldest burst, from exact integer differences: absolute epoch
            // nanoseconds as doubles would keep only ~256 ns of precision.
            var xs = new double[n];
            var ys = new double[n];
            for (int k = 0; k < n; k++)
            {
                xs[k] = (_bursts[k].MidpointTimes2 - baseMid2) / 2.0;
                ys[k] = _bursts[k].Offset;
            }
            double drift = 0.0;
            double offset;
            if (n >= 3 && xs[n - 1] - xs[0] >= _minSpanNs)
            {
                double mx = 0, my = 0;
                for (int k = 0; k < n; k++) { mx += xs[k]; my += ys[k]; }
                mx /= n; my /= n;
                double var = 0, cov = 0;
                for (int k = 0; k < n; k++)
                {
                    var += (xs[k] - mx) * (xs[k] - mx);
                    cov += (xs[k] - mx) * (ys[k] - my);
                }
                drift = var > 0 ? cov / var : 0.0;
                offset = my + drift * (xs[n - 1] - mx); // the fitted line, at the latest burst
            }
            else
            {
                offset = latest.Offset;
            }
            return new ClockEstimate
            {
                Offset = (long)Math.Round(offset),
                // Round half up on the doubled value, in integers.
                At = (latest.MidpointTimes2 >= 0 ? latest.MidpointTimes2 + 1 : latest.MidpointTimes2) / 2,
                Rtt = latest.Rtt,
                DriftPpm = drift * 1e6,
            };
        }
    }
}
