// The prompt, in VR: a world-space canvas in front of the participant with the prompt's
// questions and five anchor buttons each, selectable with the controller's laser pointer; it
// submits once every question is answered and shows the acknowledgement. Built at runtime
// (no prefab to keep in step with the questions, which come from the study's TOML).
// Everything uses unscaled time: it runs while Time.timeScale is 0.
using System;
using System.Collections.Generic;
using SeanTogether.Protocol;
using UnityEngine;
using UnityEngine.UI;

namespace SeanTogether.Unity
{
    [AddComponentMenu("sean-together/Likert Overlay")]
    public sealed class LikertOverlay : MonoBehaviour
    {
        [Tooltip("The participant's head (HMD camera). Empty: Camera.main.")]
        [SerializeField] private Transform head;
        [Tooltip("The camera pointer events are computed for (world-space canvases need one). Empty: Camera.main.")]
        [SerializeField] private Camera eventCamera;
        [SerializeField] private float distance = 1.2f;
        [SerializeField] private float heightOffset = -0.15f;
        [Tooltip("Metres per canvas pixel: 0.001 makes the 1100-pixel-wide panel 1.1 m wide.")]
        [SerializeField] private float metresPerPixel = 0.001f;
        [Tooltip("Empty: Unity's built-in font.")]
        [SerializeField] private Font font;
        [Tooltip("A raycaster added to the canvas by type name, so laser pointers of an XR toolkit reach the buttons " +
                 "without the package depending on it. XR Interaction Toolkit: the default. Empty: none.")]
        [SerializeField] private string pointerRaycasterType =
            "UnityEngine.XR.Interaction.Toolkit.UI.TrackedDeviceGraphicRaycaster, Unity.XR.Interaction.Toolkit";
        [Tooltip("Give every button a BoxCollider, for pointers that raycast physics (SteamVR's SteamVR_LaserPointer): " +
                 "forward its PointerClick target to Click(Transform).")]
        [SerializeField] private bool addColliders = true;
        [SerializeField] private string title = "Please rate the robot's most recent navigation";
        [SerializeField] private Color panelColor = new Color(0.08f, 0.09f, 0.11f, 0.94f);
        [SerializeField] private Color buttonColor = new Color(0.22f, 0.24f, 0.28f, 1f);
        [SerializeField] private Color selectedColor = new Color(0.16f, 0.52f, 0.86f, 1f);
        [SerializeField] private Color textColor = Color.white;
        [SerializeField] private float acknowledgementSeconds = 1.5f;

        private const float Width = 1100f, RowHeight = 175f, Top = 110f;

        private GameObject _canvas;
        private LikertForm _form;
        private SeanTogetherSession _session;
        private readonly List<Image[]> _choices = new List<Image[]>();
        private readonly Dictionary<Transform, Action> _clickTargets = new Dictionary<Transform, Action>();
        private Button _submit;
        private Text _status;
        private float _hideAt = float.PositiveInfinity;

        public bool IsShowing { get { return _canvas != null && _canvas.activeSelf; } }
        public string PromptId { get { return _form != null ? _form.Prompt.Id : null; } }

        /// <summary>Show a prompt. Showing the prompt already on screen (it comes again after a
        /// reconnect) keeps the participant's choices.</summary>
        public void Show(PromptInfo prompt, SeanTogetherSession session)
        {
            _session = session;
            _hideAt = float.PositiveInfinity;
            if (_form != null && _form.Prompt.Id == prompt.Id && _canvas != null)
            {
                _canvas.SetActive(true);
                Refresh();
                return;
            }
            _form = new LikertForm(prompt);
            Build(prompt);
            Place();
            Refresh();
        }

        /// <summary>A text-only panel (e.g. the session has ended).</summary>
        public void ShowMessage(string text)
        {
            _form = null;
            _hideAt = float.PositiveInfinity;
            Build(null);
            _status.text = text;
            Place();
        }

        public void OnAcknowledged(string promptId, bool duplicate)
        {
            if (_form == null || _form.Prompt.Id != promptId) return;
            _status.text = "Thank you!";
        }

        public void OnPromptClosed(string promptId, string outcome)
        {
            if (_form == null || _form.Prompt.Id != promptId || outcome == "answered") return;
            // Skipped by the experimenter or timed out: nothing to submit any more.
            _form = null;
            if (_canvas != null) _canvas.SetActive(false);
        }

        /// <summary>The simulation goes on: leave the acknowledgement up for a moment, then hide.</summary>
        public void HideAfterResume()
        {
            if (!IsShowing) return;
            _hideAt = Time.unscaledTime + (_form != null && _form.Submitted ? acknowledgementSeconds : 0f);
        }

        /// <summary>For physics-raycast laser pointers: click whatever button `target` is. True if it was one.</summary>
        public bool Click(Transform target)
        {
            Action click;
            if (target == null || !IsShowing || !_clickTargets.TryGetValue(target, out click)) return false;
            click();
            return true;
        }

        private void Update()
        {
            if (Time.unscaledTime >= _hideAt)
            {
                _hideAt = float.PositiveInfinity;
                if (_canvas != null) _canvas.SetActive(false);
                _form = null;
            }
        }

        private void Select(int question, int rating)
        {
            if (_form == null || _form.Submitted) return;
            _form.Select(question, rating);
            Refresh();
        }

        private void Submit()
        {
            if (_form == null || _session == null) return;
            List<KeyValuePair<string, int>> ratings = _form.Submit();
            if (ratings == null) return;
            _session.Answer(_form.Prompt.Id, ratings);
            Refresh();
        }

        private void Refresh()
        {
            if (_form == null) return;
            for (int q = 0; q < _choices.Count; q++)
                for (int r = 0; r < _choices[q].Length; r++)
                    _choices[q][r].color = _form.RatingOf(q) == r + 1 ? selectedColor : buttonColor;
            bool pending = _session != null && _session.Client != null && _session.Client.IsAnswerPending(_form.Prompt.Id);
            _submit.interactable = _form.CanSubmit;
            if (_form.Submitted || pending) _status.text = "Sending...";
            else if (!_form.IsComplete) _status.text = "Choose one answer for each question.";
            else _status.text = "";
        }

        // -------------------------------------------------------------------------- building

        private void Build(PromptInfo prompt)
        {
            if (_canvas != null) Destroy(_canvas);
            _choices.Clear();
            _clickTargets.Clear();
            int rows = prompt != null ? prompt.Questions.Count : 0;
            float height = Top + rows * RowHeight + (prompt != null ? 190f : 120f);

            _canvas = new GameObject("sean-together prompt", typeof(RectTransform));
            _canvas.transform.SetParent(transform, false);
            var canvas = _canvas.AddComponent<Canvas>();
            canvas.renderMode = RenderMode.WorldSpace;
            canvas.worldCamera = eventCamera != null ? eventCamera : Camera.main;
            _canvas.AddComponent<CanvasScaler>();
            _canvas.AddComponent<GraphicRaycaster>();
            if (!string.IsNullOrEmpty(pointerRaycasterType))
            {
                Type raycaster = Type.GetType(pointerRaycasterType, false);
                if (raycaster != null) _canvas.AddComponent(raycaster);
            }
            var root = (RectTransform)_canvas.transform;
            root.sizeDelta = new Vector2(Width, height);
            root.localScale = Vector3.one * metresPerPixel;

            Image panel = NewRect<Image>("panel", root, 0f, Width, height);
            panel.color = panelColor;

            Font f = font != null ? font : BuiltinFont();
            NewText(root, f, prompt != null ? title : "", 36, FontStyle.Bold, 30f, Width - 80f, 60f);
            for (int q = 0; q < rows; q++)
            {
                Question question = prompt.Questions[q];
                float y = Top + q * RowHeight;
                NewText(root, f, question.Text, 30, FontStyle.Normal, y, Width - 80f, 44f);
                var images = new Image[LikertForm.Max];
                for (int r = 0; r < LikertForm.Max; r++)
                {
                    int qi = q, rating = r + 1; // captured per button
                    float x = (r - 2) * 210f;
                    images[r] = NewButton(root, f, rating + "\n" + question.Anchors[r], x, y + 52f, 200f, 100f, 20,
                                          () => Select(qi, rating)).targetGraphic as Image;
                }
                _choices.Add(images);
            }
            if (prompt != null)
            {
                _submit = NewButton(root, f, "Submit", 0f, Top + rows * RowHeight + 10f, 320f, 80f, 30, Submit);
                _status = NewText(root, f, "", 26, FontStyle.Italic, Top + rows * RowHeight + 110f, Width - 80f, 50f);
            }
            else
            {
                _submit = null;
                _status = NewText(root, f, "", 34, FontStyle.Normal, 40f, Width - 80f, 80f);
            }
        }

        private void Place()
        {
            Transform h = head != null ? head : (Camera.main != null ? Camera.main.transform : null);
            if (h == null || _canvas == null) return;
            // Level with the participant, in front of where they face, turned towards them.
            Vector3 forward = h.forward;
            forward.y = 0f;
            if (forward.sqrMagnitude < 1e-6f) forward = Vector3.forward;
            forward.Normalize();
            Transform t = _canvas.transform;
            t.position = h.position + forward * distance + Vector3.up * heightOffset;
            t.rotation = Quaternion.LookRotation(forward, Vector3.up);
        }

        private static Font BuiltinFont()
        {
            // Arial.ttf up to Unity 2022.1; from 2022.2 asking for it throws, and the font is
            // LegacyRuntime.ttf (which older versions do not have).
            try { return Resources.GetBuiltinResource<Font>("Arial.ttf"); }
            catch (ArgumentException) { return Resources.GetBuiltinResource<Font>("LegacyRuntime.ttf"); }
        }

        // Top-centre anchored rectangles: y grows downwards from the panel's top edge.
        private static T NewRect<T>(string name, RectTransform parent, float y, float width, float height, float x = 0f) where T : Component
        {
            var go = new GameObject(name, typeof(RectTransform));
            go.transform.SetParent(parent, false);
            var rt = (RectTransform)go.transform;
            rt.anchorMin = rt.anchorMax = new Vector2(0.5f, 1f);
            rt.pivot = new Vector2(0.5f, 1f);
            rt.anchoredPosition = new Vector2(x, -y);
            rt.sizeDelta = new Vector2(width, height);
            return go.AddComponent<T>();
        }

        private Text NewText(RectTransform parent, Font f, string text, int size, FontStyle style, float y, float width, float height, float x = 0f)
        {
            Text t = NewRect<Text>("text", parent, y, width, height, x);
            t.font = f;
            t.fontSize = size;
            t.fontStyle = style;
            t.color = textColor;
            t.alignment = TextAnchor.MiddleCenter;
            t.horizontalOverflow = HorizontalWrapMode.Wrap;
            t.verticalOverflow = VerticalWrapMode.Overflow;
            t.raycastTarget = false;
            t.text = text;
            return t;
        }

        private Button NewButton(RectTransform parent, Font f, string label, float x, float y, float width, float height, int size, Action onClick)
        {
            Image image = NewRect<Image>("button", parent, y, width, height, x);
            image.color = buttonColor;
            var button = image.gameObject.AddComponent<Button>();
            button.targetGraphic = image;
            button.onClick.AddListener(() => onClick());
            Text text = NewText((RectTransform)image.transform, f, label, size, FontStyle.Normal, 0f, width - 10f, height);
            text.rectTransform.anchorMin = text.rectTransform.anchorMax = new Vector2(0.5f, 0.5f);
            text.rectTransform.pivot = new Vector2(0.5f, 0.5f);
            text.rectTransform.anchoredPosition = Vector2.zero;
            if (addColliders)
            {
                var box = image.gameObject.AddComponent<BoxCollider>();
                box.size = new Vector3(width, height, 10f);
                box.center = new Vector3(0f, -height / 2f, 0f); // the pivot is the top edge
            }
            _clickTargets[image.transform] = () => { if (button.interactable) onClick(); };
            return button;
        }
    }
}
