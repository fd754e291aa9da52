// What the Likert overlay shows and collects, without any UI: one rating 1-5 per question of a
// prompt, submittable once every question has one, and only once.
using System;
using System.Collections.Generic;
using SeanTogether.Protocol;

namespace SeanTogether
{
    public sealed class LikertForm
    {
        public const int Min = 1, Max = 5;

        private readonly int[] _ratings; // 0: not rated yet

        public PromptInfo Prompt { get; }
        public bool Submitted { get; private set; }

        public LikertForm(PromptInfo prompt)
        {
            if (prompt == null) throw new ArgumentNullException("prompt");
            if (prompt.Questions == null || prompt.Questions.Count == 0) throw new ArgumentException("a prompt without questions");
            foreach (Question q in prompt.Questions)
                if (q.Anchors == null || q.Anchors.Count != Max)
                    throw new ArgumentException("question '" + q.Id + "' needs " + Max + " anchor labels");
            Prompt = prompt;
            _ratings = new int[prompt.Questions.Count];
        }

        public int QuestionCount { get { return _ratings.Length; } }

        /// <summary>0 when the question has no rating yet.</summary>
        public int RatingOf(int question) { return _ratings[question]; }

        /// <summary>Choose (or change) a rating; ignored after submitting.</summary>
        public void Select(int question, int rating)
        {
            if (question < 0 || question >= _ratings.Length) throw new ArgumentOutOfRangeException("question");
            if (rating < Min || rating > Max) throw new ArgumentOutOfRangeException("rating");
            if (!Submitted) _ratings[question] = rating;
        }

        public bool IsComplete
        {
            get
            {
                foreach (int r in _ratings) if (r == 0) return false;
                return true;
            }
        }

        public bool CanSubmit { get { return IsComplete && !Submitted; } }

        /// <summary>The ratings in question order, marking the form submitted; null if it cannot
        /// be submitted (incomplete, or already submitted).</summary>
        public List<KeyValuePair<string, int>> Submit()
        {
            if (!CanSubmit) return null;
            Submitted = true;
            var result = new List<KeyValuePair<string, int>>();
            for (int k = 0; k < _ratings.Length; k++)
                result.Add(new KeyValuePair<string, int>(Prompt.Questions[k].Id, _ratings[k]));
            return result;
        }
    }
}
