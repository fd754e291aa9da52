// Stand-ins for the few UnityEngine types the package's MonoBehaviours use, with Unity's
// signatures, so CI can compile Runtime/Unity under Mono without Unity: a typo or a wrong
// member there fails the build. Compile-only: nothing here behaves like Unity, and members whose
// behaviour would matter throw. Never copy these into a Unity project (this folder's asmdef has
// a define constraint that is never set, so Unity does not compile it).
using System;
using System.Collections.Generic;

namespace UnityEngine
{
    public class Object
    {
        public string name { get; set; }
        public int GetInstanceID() { throw new NotSupportedException("stand-in: compile only"); }
        public static void Destroy(Object obj) { throw new NotSupportedException("stand-in: compile only"); }
        public static implicit operator bool(Object o) { return !ReferenceEquals(o, null); }
    }

    public class Component : Object
    {
        public GameObject gameObject { get { throw new NotSupportedException("stand-in: compile only"); } }
        public Transform transform { get { throw new NotSupportedException("stand-in: compile only"); } }
        public T GetComponent<T>() where T : Component { throw new NotSupportedException("stand-in: compile only"); }
    }

    public class Behaviour : Component
    {
        public bool enabled { get; set; }
    }

    public class MonoBehaviour : Behaviour { }

    public sealed class GameObject : Object
    {
        public GameObject(string name, params Type[] components) { this.name = name; }
        public Transform transform { get { throw new NotSupportedException("stand-in: compile only"); } }
        public bool activeSelf { get { throw new NotSupportedException("stand-in: compile only"); } }
        public bool activeInHierarchy { get { throw new NotSupportedException("stand-in: compile only"); } }
        public void SetActive(bool value) { throw new NotSupportedException("stand-in: compile only"); }
        public T AddComponent<T>() where T : Component { throw new NotSupportedException("stand-in: compile only"); }
        public Component AddComponent(Type componentType) { throw new NotSupportedException("stand-in: compile only"); }
        public T GetComponent<T>() where T : Component { throw new NotSupportedException("stand-in: compile only"); }
        public static GameObject[] FindGameObjectsWithTag(string tag) { throw new NotSupportedException("stand-in: compile only"); }
    }

    public class Transform : Component, IEnumerable<Transform>
    {
        public Vector3 position { get; set; }
        public Quaternion rotation { get; set; }
        public Vector3 localScale { get; set; }
        public Vector3 forward { get { throw new NotSupportedException("stand-in: compile only"); } }
        public int childCount { get { throw new NotSupportedException("stand-in: compile only"); } }
        public Transform GetChild(int index) { throw new NotSupportedException("stand-in: compile only"); }
        public void SetParent(Transform parent, bool worldPositionStays) { throw new NotSupportedException("stand-in: compile only"); }
        public void SetPositionAndRotation(Vector3 position, Quaternion rotation) { throw new NotSupportedException("stand-in: compile only"); }
        public void RotateAround(Vector3 point, Vector3 axis, float angle) { throw new NotSupportedException("stand-in: compile only"); }
        public IEnumerator<Transform> GetEnumerator() { throw new NotSupportedException("stand-in: compile only"); }
        System.Collections.IEnumerator System.Collections.IEnumerable.GetEnumerator() { return GetEnumerator(); }
    }

    public sealed class RectTransform : Transform
    {
        public Vector2 anchorMin { get; set; }
        public Vector2 anchorMax { get; set; }
        public Vector2 pivot { get; set; }
        public Vector2 anchoredPosition { get; set; }
        public Vector2 sizeDelta { get; set; }
    }

    public struct Vector2
    {
        public float x, y;
        public Vector2(float x, float y) { this.x = x; this.y = y; }
        public static Vector2 zero { get { return new Vector2(0, 0); } }
    }

    public struct Vector3
    {
        public float x, y, z;
        public Vector3(float x, float y, float z) { this.x = x; this.y = y; this.z = z; }
        public static Vector3 up { get { return new Vector3(0, 1, 0); } }
        public static Vector3 forward { get { return new Vector3(0, 0, 1); } }
        public static Vector3 one { get { return new Vector3(1, 1, 1); } }
        public float sqrMagnitude { get { return x * x + y * y + z * z; } }
        public void Normalize() { throw new NotSupportedException("stand-in: compile only"); }
        public static Vector3 operator +(Vector3 a, Vector3 b) { return new Vector3(a.x + b.x, a.y + b.y, a.z + b.z); }
        public static Vector3 operator -(Vector3 a, Vector3 b) { return new Vector3(a.x - b.x, a.y - b.y, a.z - b.z); }
        public static Vector3 operator *(Vector3 a, float d) { return new Vector3(a.x * d, a.y * d, a.z * d); }
        public static Vector3 operator *(float d, Vector3 a) { return new Vector3(a.x * d, a.y * d, a.z * d); }
    }

    public struct Quaternion
    {
        public float x, y, z, w;
        public Quaternion(float x, float y, float z, float w) { this.x = x; this.y = y; this.z = z; this.w = w; }
        public static Quaternion LookRotation(Vector3 forward, Vector3 upwards) { throw new NotSupportedException("stand-in: compile only"); }
    }

    public struct Color
    {
        public float r, g, b, a;
        public Color(float r, float g, float b, float a) { this.r = r; this.g = g; this.b = b; this.a = a; }
        public static Color white { get { return new Color(1, 1, 1, 1); } }
    }

    public static class Time
    {
        public static float timeScale { get; set; }
        public static float unscaledTime { get { throw new NotSupportedException("stand-in: compile only"); } }
    }

    public static class Debug
    {
        public static void Log(object message) { Console.WriteLine(message); }
        public static void LogWarning(object message) { Console.WriteLine(message); }
        public static void LogError(object message) { Console.WriteLine(message); }
    }

    public sealed class Camera : Behaviour
    {
        public static Camera main { get { throw new NotSupportedException("stand-in: compile only"); } }
    }

    public sealed class Font : Object { }

    public static class Resources
    {
        public static T GetBuiltinResource<T>(string path) where T : Object { throw new NotSupportedException("stand-in: compile only"); }
    }

    public enum RenderMode { ScreenSpaceOverlay, ScreenSpaceCamera, WorldSpace }

    public sealed class Canvas : Behaviour
    {
        public RenderMode renderMode { get; set; }
        public Camera worldCamera { get; set; }
    }

    public class Collider : Component { }

    public sealed class BoxCollider : Collider
    {
        public Vector3 size { get; set; }
        public Vector3 center { get; set; }
    }

    public enum FontStyle { Normal, Bold, Italic, BoldAndItalic }
    public enum TextAnchor { UpperLeft, UpperCenter, UpperRight, MiddleLeft, MiddleCenter, MiddleRight, LowerLeft, LowerCenter, LowerRight }
    public enum HorizontalWrapMode { Wrap, Overflow }
    public enum VerticalWrapMode { Truncate, Overflow }

    [AttributeUsage(AttributeTargets.Field)] public sealed class SerializeField : Attribute { }

    [AttributeUsage(AttributeTargets.Field)]
    public sealed class HeaderAttribute : Attribute { public HeaderAttribute(string header) { } }

    [AttributeUsage(AttributeTargets.Field)]
    public sealed class TooltipAttribute : Attribute { public TooltipAttribute(string tooltip) { } }

    [AttributeUsage(AttributeTargets.Class)]
    public sealed class AddComponentMenu : Attribute { public AddComponentMenu(string menuName) { } }

    [AttributeUsage(AttributeTargets.Class)]
    public sealed class DisallowMultipleComponent : Attribute { }
}

namespace UnityEngine.Events
{
    public delegate void UnityAction();
    public delegate void UnityAction<T0>(T0 arg0);
    public delegate void UnityAction<T0, T1>(T0 arg0, T1 arg1);

    public class UnityEvent
    {
        public void AddListener(UnityAction call) { throw new NotSupportedException("stand-in: compile only"); }
        public void Invoke() { throw new NotSupportedException("stand-in: compile only"); }
    }

    public abstract class UnityEvent<T0>
    {
        public void AddListener(UnityAction<T0> call) { throw new NotSupportedException("stand-in: compile only"); }
        public void Invoke(T0 arg0) { throw new NotSupportedException("stand-in: compile only"); }
    }

    public abstract class UnityEvent<T0, T1>
    {
        public void AddListener(UnityAction<T0, T1> call) { throw new NotSupportedException("stand-in: compile only"); }
        public void Invoke(T0 arg0, T1 arg1) { throw new NotSupportedException("stand-in: compile only"); }
    }
}

namespace UnityEngine
{
    public struct Rect
    {
        public float x, y, width, height;
        public Rect(float x, float y, float width, float height) { this.x = x; this.y = y; this.width = width; this.height = height; }
    }

    public static class GUI
    {
        public static void Label(Rect position, string text) { throw new System.NotSupportedException("stand-in: compile only"); }
    }
}
