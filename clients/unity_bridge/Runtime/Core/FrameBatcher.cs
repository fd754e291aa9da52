// Frames are captured on Unity's main thread (or a sensor callback) and sent in batches by the
// socket's sender: this buffer sits between them. Each frame is encoded at capture, with its
// stream's next sequence number and its capture time, so the sender only joins strings.
using System;
using System.Collections.Generic;

namespace SeanTogether.Protocol
{
    public sealed class FrameBatch
    {
        public string Json;
        public int Count;
    }

    public sealed class FrameBatcher
    {
        private readonly object _lock = new object();
        private readonly Dictionary<string, StreamKind> _kinds = new Dictionary<string, StreamKind>(StringComparer.Ordinal);
        private readonly Dictionary<string, long> _nextSeq = new Dictionary<string, long>(StringComparer.Ordinal);
        private readonly Queue<string> _pending = new Queue<string>();
        private readonly int _maxBuffered;
        private long _captured, _overflow;

        /// <param name="maxBuffered">frames kept while the connection is down; beyond it the
        /// oldest go (their sequence numbers leave a gap the recording shows)</param>
        public FrameBatcher(IEnumerable<StreamInfo> streams, int maxBuffered)
        {
            if (maxBuffered < 1) throw new ArgumentOutOfRangeException("maxBuffered");
            foreach (StreamInfo s in streams)
            {
                if (_kinds.ContainsKey(s.Name)) throw new ArgumentException("stream '" + s.Name + "' announced twice");
                _kinds.Add(s.Name, s.Kind);
                _nextSeq.Add(s.Name, 0);
            }
            _maxBuffered = maxBuffered;
        }

        public bool Knows(string stream) { return _kinds.ContainsKey(stream); }

        public int Buffered { get { lock (_lock) return _pending.Count; } }
        public long Captured { get { lock (_lock) return _captured; } }
        /// <summary>Frames discarded because the buffer was full.</summary>
        public long Overflowed { get { lock (_lock) return _overflow; } }

        /// <summary>Queue one frame captured at client time t; returns its sequence number.
        /// Thread-safe. A stream that was not announced, or data of another kind, is a bug in the
        /// caller and throws rather than reach the server as an error.</summary>
        public long Capture(string stream, long t, FrameData data)
        {
            StreamKind kind;
            if (stream == null || !_kinds.TryGetValue(stream, out kind))
                throw new ArgumentException("stream '" + stream + "' is not announced", "stream");
            if (data.Json == null) throw new ArgumentException("empty frame data", "data");
            if (data.Kind != kind)
                throw new ArgumentException("stream '" + stream + "' carries " + StreamKinds.WireName(kind) +
                                            ", not " + StreamKinds.WireName(data.Kind), "data");
            lock (_lock)
            {
                long seq = _nextSeq[stream];
                _nextSeq[stream] = seq + 1;
                _pending.Enqueue(ClientMessages.Frame(stream, seq, t, data));
                _captured++;
                while (_pending.Count > _maxBuffered)
                {
                    _pending.Dequeue();
                    _overflow++;
                }
                return seq;
            }
        }

        /// <summary>The oldest buffered frames as one `frames` message of at most maxFrames frames
        /// and about maxChars characters (a single larger frame still goes alone); null when
        /// nothing is buffered. What is not taken stays for the next call.</summary>
        public FrameBatch TakeBatch(int maxFrames, int maxChars)
        {
            if (maxFrames < 1 || maxFrames > WireProtocol.MaxFramesPerMessage) throw new ArgumentOutOfRangeException("maxFrames");
            var chunk = new List<string>();
            lock (_lock)
            {
                int chars = 0;
                while (_pending.Count > 0 && chunk.Count < maxFrames)
                {
                    string next = _pending.Peek();
                    if (chunk.Count > 0 && chars + next.Length + 1 > maxChars) break;
                    chunk.Add(_pending.Dequeue());
                    chars += next.Length + 1;
                }
            }
            if (chunk.Count == 0) return null;
            return new FrameBatch { Json = ClientMessages.Frames(chunk), Count = chunk.Count };
        }
    }
}
