// The client's clock: integer nanoseconds since the Unix epoch, driven by the monotonic
// Stopwatch after one reading of the wall clock, so it never jumps (an NTP step mid-session would
// otherwise tear the recording's timeline). Capture times of frames and taps are read from it.
using System;
using System.Diagnostics;

namespace SeanTogether
{
    public interface IClientClock
    {
        /// <summary>Now, in nanoseconds since the Unix epoch on this client's clock.</summary>
        long NowNs();

        /// <summary>How many times faster than real time the clock runs (the server's
        /// welcome.time_scale: 1 in a study, more in demos and tests).</summary>
        double TimeScale { get; }

        /// <summary>Run at another speed from now on, without a jump.</summary>
        void SetTimeScale(double scale);
    }

    public sealed class MonotonicClock : IClientClock
    {
        private const long UnixEpochTicks = 621355968000000000L; // DateTime ticks of 1970-01-01

        // Immutable, swapped whole, so readers on other threads never see half an update.
        private sealed class Anchor
        {
            public readonly long BaseNs;
            public readonly long StopwatchTicks;
            public readonly double Scale;

            public Anchor(long baseNs, long stopwatchTicks, double scale)
            {
                BaseNs = baseNs; StopwatchTicks = stopwatchTicks; Scale = scale;
            }
        }

        private volatile Anchor _anchor;
        private readonly object _lock = new object();

        public MonotonicClock()
        {
            long ticks = Stopwatch.GetTimestamp();
            _anchor = new Anchor((DateTime.UtcNow.Ticks - UnixEpochTicks) * 100, ticks, 1.0);
        }

        public double TimeScale { get { return _anchor.Scale; } }

        public long NowNs() { return At(_anchor, Stopwatch.GetTimestamp()); }

        public void SetTimeScale(double scale)
        {
            if (!(scale > 0) || double.IsInfinity(scale)) throw new ArgumentOutOfRangeException("scale");
            lock (_lock)
            {
                Anchor a = _anchor;
                if (a.Scale == scale) return;
                long ticks = Stopwatch.GetTimestamp();
                _anchor = new Anchor(At(a, ticks), ticks, scale);
            }
        }

        private static long At(Anchor a, long ticks)
        {
            long elapsed = TicksToNs(ticks - a.StopwatchTicks);
            if (a.Scale == 1.0) return a.BaseNs + elapsed;
            return a.BaseNs + (long)(elapsed * a.Scale);
        }

        /// <summary>Stopwatch ticks to nanoseconds without overflow for any session length.</summary>
        public static long TicksToNs(long ticks)
        {
            long f = Stopwatch.Frequency;
            long seconds = ticks / f;
            long rest = ticks % f;
            return seconds * 1000000000L + rest * 1000000000L / f;
        }
    }
}
