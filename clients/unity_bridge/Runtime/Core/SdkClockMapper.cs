// Maps a sensor SDK's own timestamps (SRanipal: integer milliseconds on the eye tracker's clock)
// to the client clock, so a frame carries when the SDK captured it rather than when Unity read
// it. Reading a sample only ever happens after its capture, so the smallest
// (read time - SDK time) seen over a recent window is the best estimate of the offset between
// the clocks; it keeps the SDK's own spacing of samples exact and follows slow drift.
using System;
using System.Collections.Generic;

namespace SeanTogether
{
    public sealed class SdkClockMapper
    {
        private readonly long _unitNs;
        private readonly long _windowNs;
        // (read time, read - sdk) pairs; their differences increase from front to back, so the
        // front is the window's minimum (a monotonic deque).
        private readonly LinkedList<KeyValuePair<long, long>> _window = new LinkedList<KeyValuePair<long, long>>();
        private long _lastSdk = long.MinValue;

        /// <param name="unitNs">nanoseconds per SDK tick (1,000,000 for milliseconds)</param>
        /// <param name="windowNs">how far back the minimum looks (client time)</param>
        public SdkClockMapper(long unitNs, long windowNs = 10000000000L)
        {
            if (unitNs <= 0) throw new ArgumentOutOfRangeException("unitNs");
            if (windowNs <= 0) throw new ArgumentOutOfRangeException("windowNs");
            _unitNs = unitNs;
            _windowNs = windowNs;
        }

        /// <summary>Client time of an SDK sample read at client time `readAt`. `scale` is the
        /// client clock's time scale (1 in a study): SDK ticks are real time.</summary>
        public long Map(long sdkTime, long readAt, double scale = 1.0)
        {
            long sdkNs = scale == 1.0 ? sdkTime * _unitNs : (long)(sdkTime * _unitNs * scale);
            if (sdkTime < _lastSdk) _window.Clear(); // the SDK restarted its clock: start over
            _lastSdk = sdkTime;
            long diff = readAt - sdkNs;
            while (_window.Count > 0 && _window.Last.Value.Value >= diff) _window.RemoveLast();
            _window.AddLast(new KeyValuePair<long, long>(readAt, diff));
            while (_window.First.Value.Key < readAt - _windowNs) _window.RemoveFirst();
            return sdkNs + _window.First.Value.Value;
        }
    }
}
