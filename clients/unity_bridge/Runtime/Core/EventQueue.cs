// The socket runs on background tasks; Unity's API may only be touched from the main thread.
// Everything the session client learns is posted here and drained by a MonoBehaviour's Update
// (or, in the Mono tests, by a loop standing in for it).
using System;
using System.Collections.Concurrent;
using System.Threading;

namespace SeanTogether
{
    public sealed class EventQueue<T>
    {
        private readonly ConcurrentQueue<T> _items = new ConcurrentQueue<T>();
        private readonly SemaphoreSlim _available = new SemaphoreSlim(0);

        public int Count { get { return _items.Count; } }

        public void Post(T item)
        {
            _items.Enqueue(item);
            _available.Release();
        }

        public bool TryTake(out T item)
        {
            if (_items.TryDequeue(out item))
            {
                _available.Wait(0); // keep the count in step; never blocks here
                return true;
            }
            return false;
        }

        /// <summary>Hand up to `max` queued items to `handler`, in order, on the calling thread.
        /// The bound keeps one Update from stalling a frame when a burst arrives.</summary>
        public int Drain(Action<T> handler, int max = int.MaxValue)
        {
            int n = 0;
            T item;
            while (n < max && TryTake(out item))
            {
                handler(item);
                n++;
            }
            return n;
        }

        /// <summary>Wait up to `timeout` for an item (tests and tools; Unity polls instead).</summary>
        public bool TryTake(out T item, TimeSpan timeout)
        {
            DateTime deadline = DateTime.UtcNow + timeout;
            while (true)
            {
                if (_items.TryDequeue(out item)) { _available.Wait(0); return true; }
                TimeSpan left = deadline - DateTime.UtcNow;
                // A count without an item is possible (a Post between its enqueue and release
                // raced a TryTake); it only costs one more turn of this loop.
                if (left <= TimeSpan.Zero || !_available.Wait(left)) { item = default(T); return false; }
                if (_items.TryDequeue(out item)) return true;
            }
        }
    }
}
