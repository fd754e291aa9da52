// Stand-ins for the uGUI types (com.unity.ugui) LikertOverlay uses; compile-only, as UnityEngine.cs.
using System;
using UnityEngine.Events;

namespace UnityEngine.UI
{
    public abstract class Graphic : Behaviour
    {
        public Color color { get; set; }
        public bool raycastTarget { get; set; }
        public RectTransform rectTransform { get { throw new NotSupportedException("stand-in: compile only"); } }
    }

    public class Image : Graphic { }

    public class Text : Graphic
    {
        public Font font { get; set; }
        public int fontSize { get; set; }
        public FontStyle fontStyle { get; set; }
        public TextAnchor alignment { get; set; }
        public HorizontalWrapMode horizontalOverflow { get; set; }
        public VerticalWrapMode verticalOverflow { get; set; }
        public string text { get; set; }
    }

    public class Selectable : Behaviour
    {
        public bool interactable { get; set; }
        public Graphic targetGraphic { get; set; }
    }

    public class Button : Selectable
    {
        public class ButtonClickedEvent : UnityEvent { }
        public ButtonClickedEvent onClick { get; set; }
    }

    public class CanvasScaler : Behaviour { }

    public class GraphicRaycaster : Behaviour { }
}
