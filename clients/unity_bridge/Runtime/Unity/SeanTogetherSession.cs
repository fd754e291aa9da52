// Connects a SEAN scene to a sean-together session: streams the robot, the participant and the
// other pedestrians in the map frame, freezes the simulation while the protocol pauses (and
// shows the prompt), and raises the behaviour switches as events (with SEAN, the ROS adapter
// executes them on the robot: docs/robot.md, Robot Adapter below).
// Thin on purpose: the protocol lives in SeanTogether.Core (SessionClient), which is tested
// under Mono against a real server; this class only moves data between it and the scene.
using System;
using System.Collections.Generic;
using SeanTogether.Protocol;
using UnityEngine;
using UnityEngine.Events;

namespace SeanTogether.Unity
{
    [Serializable] public class BehaviourChangedEvent : UnityEvent<string, string> { } // behaviour, previous (or null)
    [Serializable] public class TaskStartedEvent : UnityEvent<int, string> { }        // task index, task name
    [Serializable] public class TaskEndedEvent : UnityEvent<int, string> { }          // task index, reason
    [Serializable] public class SessionEndedEvent : UnityEvent<string> { }            // reason

    [AddComponentMenu("sean-together/Sean Together Session")]
    [DisallowMultipleComponent]
    public sealed class SeanTogetherSession : MonoBehaviour
    {
        [Header("Server")]
        [Tooltip("The server's websocket, ws://HOST:PORT/ws (an http:// URL works too). " +
                 "Overridden by the command-line option -sean-together-url.")]
        [SerializeField] private string serverUrl = "ws://127.0.0.1:8000/ws";
        [Tooltip("The session's device token: world_token from GET /api/sessions/{id}/credentials. " +
                 "Overridden by -sean-together-token or the SEAN_TOGETHER_WORLD_TOKEN environment variable.")]
        [SerializeField] private string deviceToken = "";
        [SerializeField] private bool connectOnStart = true;
        [Tooltip("Frames batches sent per second.")]
        [SerializeField] private float batchesPerSecond = 20f;

        [Header("Division of work (docs/robot.md)")]
        [Tooltip("The ROS adapter (sean-together ros-adapter) is the session's robot: it executes the " +
                 "behaviours on SEAN's robot through ROS, streams the robot, the pedestrians, the map " +
                 "and the goal, and reports goal_reached. The bridge then streams the participant only " +
                 "(pose, gaze, face) and still freezes the simulation and shows the overlay.")]
        [SerializeField] private bool robotAdapter = false;

        [Header("Scene (map frame: x = Unity z, y = -Unity x, yaw CCW)")]
        [Tooltip("Optional: where the map's origin lies in the Unity world (its +z is map +x). Empty: the world origin.")]
        [SerializeField] private Transform mapOrigin;
        [Tooltip("The robot's base (its forward axis is the robot's heading).")]
        [SerializeField] private Transform robot;
        [Tooltip("The participant's body (e.g. the XR rig or avatar root). Empty: the head's position and heading.")]
        [SerializeField] private Transform participantBody;
        [Tooltip("The participant's head: the HMD camera.")]
        [SerializeField] private Transform participantHead;
        [Tooltip("Optional: the XR rig root, moved so the participant stands at each task's start.")]
        [SerializeField] private Transform participantRig;
        [Tooltip("Every active child is a pedestrian (SEAN spawns its agents under one parent).")]
        [SerializeField] private Transform pedestriansRoot;
        [Tooltip("Also stream every GameObject with this tag as a pedestrian (SEAN tags its agents 'NavAgent'). Empty: off.")]
        [SerializeField] private string pedestrianTag = "";
        [SerializeField] private float poseRateHz = 60f;
        [Tooltip("Put the robot at each task's start pose. Off when SEAN's own task logic places it.")]
        [SerializeField] private bool placeRobotAtStart = false;
        [Tooltip("Optional: moved to each task's goal (the red cross).")]
        [SerializeField] private Transform goalMarker;
        [Tooltip("Report goal_reached when the robot is this close to the goal (metres, map frame). 0: only by ReportGoalReached().")]
        [SerializeField] private float goalRadius = 1.0f;
        [Tooltip("Keep streaming poses while the simulation is frozen (they do not change).")]
        [SerializeField] private bool streamWhilePaused = false;

        [Header("Pause")]
        [Tooltip("Set Time.timeScale to 0 during a pause (SEAN's physics, agents and ROS /clock stand still).")]
        [SerializeField] private bool freezeTimeOnPause = true;
        [SerializeField] private LikertOverlay overlay;

        [Header("Events (on the main thread)")]
        public BehaviourChangedEvent onBehaviour = new BehaviourChangedEvent();
        public TaskStartedEvent onTaskStarted = new TaskStartedEvent();
        public TaskEndedEvent onTaskEnded = new TaskEndedEvent();
        public UnityEvent onPaused = new UnityEvent();
        public UnityEvent onResumed = new UnityEvent();
        public SessionEndedEvent onSessionEnded = new SessionEndedEvent();

        /// <summary>Every server message, for code that wants more than the UnityEvents.</summary>
        public event Action<ServerMessage> MessageReceived;
        /// <summary>A task began (or, IsCatchUp, was already under way when this world connected).</summary>
        public event Action<TaskStarted> TaskStartedReceived;
        public event Action<BehaviourMessage> BehaviourChanged;

        public SessionClient Client { get; private set; }
        public bool IsFrozen { get; private set; }
        public int TaskIndex { get; private set; }
        public string CurrentBehaviour { get; private set; }
        public string Status { get; private set; }
        public MapFrame Frame { get; private set; }
        /// <summary>True when the ROS adapter is the session's robot (see the field's tooltip).</summary>
        public bool RobotAdapter { get { return robotAdapter; } }

        private float _savedTimeScale = 1f;
        private float _lastPoseAt = float.NegativeInfinity;
        private MapPose? _goal;
        private bool _goalSent;
        private bool _taskRunning;
        private readonly List<PedestrianPose> _agents = new List<PedestrianPose>();
        private readonly HashSet<Transform> _seen = new HashSet<Transform>();

        private void Awake()
        {
            TaskIndex = -1;
            Status = "not connected";
            ReadCommandLine();
        }

        private void Start()
        {
            if (connectOnStart) Connect();
        }

        /// <summary>Connect with the configured URL and token (again, after Disconnect).</summary>
        public void Connect()
        {
            if (Client != null) return;
            if (string.IsNullOrEmpty(deviceToken))
            {
                Status = "no device token";
                Debug.LogError("sean-together: no device token. Paste world_token from GET /api/sessions/{id}/credentials " +
                               "into SeanTogetherSession, or start with -sean-together-token TOKEN.");
                return;
            }
            Frame = MapFrameFromScene();
            Client = new SessionClient(new SessionClientOptions
            {
                ServerUrl = serverUrl,
                Token = deviceToken,
                FlushHz = batchesPerSecond > 0 ? batchesPerSecond : 20,
                Streams = robotAdapter ? StreamInfo.ParticipantOnly() : StreamInfo.Standard(),
            });
            Client.Start();
            Status = "connecting to " + Client.ServerUri;
        }

        public void Disconnect()
        {
            if (Client == null) return;
            Client.Stop(TimeSpan.FromSeconds(1));
            Client = null;
            Unfreeze();
            Status = "disconnected";
        }

        private void OnDestroy() { Disconnect(); }
        private void OnApplicationQuit() { Disconnect(); }

        private void Update()
        {
            if (Client == null) return;
            // At most 64 per frame: a burst after a reconnect must not stall a frame.
            Client.Events.Drain(Handle, 64);
        }

        private void LateUpdate()
        {
            // After SEAN moved its agents in Update: these are the poses this frame shows.
            if (Client == null || (IsFrozen && !streamWhilePaused)) return;
            float now = Time.unscaledTime;
            if (poseRateHz > 0 && now - _lastPoseAt < 0.999f / poseRateHz) return;
            _lastPoseAt = now;
            long t = Client.Clock.NowNs();
            CapturePoses(t);
            CheckGoal(t);
        }

        // ------------------------------------------------------------------------------ streaming

        private void CapturePoses(long t)
        {
            MapFrame frame = Frame;
            if (robot != null && !robotAdapter)
            {
                MapPose p = frame.ToMap(ToVec(robot.position), ToQuat(robot.rotation));
                Client.Capture("robot_pose", t, FrameData.RobotPose(p.X, p.Y, p.Yaw));
            }
            Transform body = participantBody != null ? participantBody : participantHead;
            if (body != null)
            {
                MapPose p = frame.ToMap(ToVec(participantHead != null ? participantHead.position : body.position), ToQuat(body.rotation));
                double yaw = participantBody != null ? p.Yaw : frame.HeadYaw(ToQuat(body.rotation));
                double? headYaw = participantHead != null ? frame.HeadYaw(ToQuat(participantHead.rotation)) : (double?)null;
                Client.Capture("participant_pose", t, FrameData.ParticipantPose(p.X, p.Y, yaw, headYaw));
            }
            if (!robotAdapter && (pedestriansRoot != null || !string.IsNullOrEmpty(pedestrianTag)))
            {
                CollectPedestrians(frame);
                Client.Capture("pedestrians", t, FrameData.Pedestrians(_agents));
            }
        }

        private void CollectPedestrians(MapFrame frame)
        {
            _agents.Clear();
            _seen.Clear();
            if (pedestriansRoot != null)
            {
                for (int k = 0; k < pedestriansRoot.childCount; k++) AddAgent(pedestriansRoot.GetChild(k), frame);
            }
            if (!string.IsNullOrEmpty(pedestrianTag))
            {
                foreach (GameObject go in GameObject.FindGameObjectsWithTag(pedestrianTag)) AddAgent(go.transform, frame);
            }
        }

        private void AddAgent(Transform agent, MapFrame frame)
        {
            if (!agent.gameObject.activeInHierarchy || agent == robot || !_seen.Add(agent)) return;
            MapPose p = frame.ToMap(ToVec(agent.position), ToQuat(agent.rotation));
            // Name plus instance id: SEAN's spawned agents share prefab names, and the id must
            // stay the same for one agent across frames.
            _agents.Add(new PedestrianPose(agent.name + "#" + agent.GetInstanceID(), p.X, p.Y, p.Yaw));
        }

        private void CheckGoal(long t)
        {
            if (robotAdapter || !_taskRunning || _goalSent || !_goal.HasValue || goalRadius <= 0 || robot == null) return;
            MapPose p = Frame.ToMap(ToVec(robot.position), ToQuat(robot.rotation));
            double dx = p.X - _goal.Value.X, dy = p.Y - _goal.Value.Y;
            if (dx * dx + dy * dy <= goalRadius * goalRadius) SendGoalReached(t);
        }

        /// <summary>Tell the server the robot reached the current task's goal (SEAN's own task
        /// logic may call this instead of relying on goalRadius).</summary>
        public void ReportGoalReached()
        {
            if (robotAdapter)
            {
                Debug.LogWarning("sean-together: the ROS adapter reports goal_reached in this session (Robot Adapter is on)");
                return;
            }
            if (Client != null && TaskIndex >= 0) SendGoalReached(Client.Clock.NowNs());
        }

        private void SendGoalReached(long t)
        {
            _goalSent = true;
            Client.GoalReached(TaskIndex, t);
        }

        /// <summary>Send the map the robot localises against (once per task or when it changes),
        /// as nav_msgs/OccupancyGrid: row-major from the origin, 0 free .. 100 occupied, -1 unknown.</summary>
        public void SendOccupancy(double resolution, int width, int height, MapPose origin, sbyte[] cells)
        {
            if (Client == null) return;
            if (robotAdapter)
            {
                Debug.LogWarning("sean-together: the ROS adapter sends the map in this session (Robot Adapter is on)");
                return;
            }
            Client.Capture("occupancy", Client.Clock.NowNs(),
                FrameData.Occupancy(resolution, width, height, origin.X, origin.Y, origin.Yaw, cells));
        }

        /// <summary>Submit the participant's ratings of the open prompt (the overlay calls this).</summary>
        public void Answer(string promptId, IList<KeyValuePair<string, int>> ratings)
        {
            if (Client != null) Client.Answer(promptId, ratings, Client.Clock.NowNs());
        }

        // ------------------------------------------------------------------------- server events

        private void Handle(SessionEvent e)
        {
            var connected = e as ConnectedEvent;
            if (connected != null) { OnConnected(connected.Welcome); return; }
            var message = e as MessageEvent;
            if (message != null) { OnMessage(message.Message); return; }
            var synced = e as ClockSyncedEvent;
            if (synced != null) { Status = "streaming (clock " + synced.Estimate + ")"; return; }
            var disconnected = e as DisconnectedEvent;
            if (disconnected != null)
            {
                Status = "reconnecting";
                Debug.LogWarning("sean-together: connection lost (" + (disconnected.CloseCode.HasValue ? disconnected.CloseCode + " " : "") +
                                 disconnected.Reason + "); retrying in " + disconnected.RetryInSeconds.ToString("F1") + " s");
                return;
            }
            var warning = e as WarningEvent;
            if (warning != null) { Debug.LogWarning("sean-together: " + warning.Text); return; }
            var stopped = e as StoppedEvent;
            if (stopped != null)
            {
                Status = "stopped: " + stopped.Reason;
                if (stopped.Fatal) Debug.LogError("sean-together: " + stopped.Reason);
                else Debug.Log("sean-together: " + stopped.Reason);
            }
        }

        private void OnConnected(Welcome welcome)
        {
            Status = "connected to session " + welcome.SessionId;
            Debug.Log("sean-together: connected to session " + welcome.SessionId + " (" + welcome.State.Phase + ")");
            if (welcome.State.Mode != "vr")
                Debug.LogWarning("sean-together: this session runs in '" + welcome.State.Mode + "' mode; the Unity bridge is the VR world");
            // The session may have moved on while we were away (resumed by the experimenter, or
            // paused by a server restart): its state decides. A pause also arrives as `pause`.
            if (welcome.State.IsPaused) Freeze();
            else Unfreeze();
            if (welcome.State.Phase == "ended" || welcome.State.Phase == "between_tasks") _taskRunning = false;
        }

        private void OnMessage(ServerMessage m)
        {
            var started = m as TaskStarted;
            if (started != null) OnTaskStarted(started);
            var behaviour = m as BehaviourMessage;
            if (behaviour != null)
            {
                CurrentBehaviour = behaviour.Behaviour;
                if (BehaviourChanged != null) BehaviourChanged(behaviour);
                onBehaviour.Invoke(behaviour.Behaviour, behaviour.Previous);
            }
            var pause = m as PauseMessage;
            if (pause != null)
            {
                Freeze();
                if (pause.Prompt != null && overlay != null) overlay.Show(pause.Prompt, this);
            }
            var closed = m as PromptClosedMessage;
            if (closed != null && overlay != null) overlay.OnPromptClosed(closed.PromptId, closed.Outcome);
            var ack = m as AnswerAckMessage;
            if (ack != null && overlay != null) overlay.OnAcknowledged(ack.PromptId, ack.Duplicate);
            if (m is ResumeMessage) Unfreeze();
            var ended = m as TaskEndedMessage;
            if (ended != null)
            {
                _taskRunning = false;
                onTaskEnded.Invoke(ended.TaskIndex, ended.Reason);
            }
            var sessionEnded = m as SessionEndedMessage;
            if (sessionEnded != null)
            {
                _taskRunning = false;
                Unfreeze();
                if (overlay != null) overlay.ShowMessage("The session has ended. Thank you!");
                onSessionEnded.Invoke(sessionEnded.Reason);
            }
            var error = m as ErrorMessage;
            if (error != null) Debug.LogWarning("sean-together: server error " + error.Code + " (" + error.Ref + "): " + error.Message);
            if (MessageReceived != null) MessageReceived(m);
        }

        private void OnTaskStarted(TaskStarted m)
        {
            bool sameTask = m.TaskIndex == TaskIndex;
            TaskIndex = m.TaskIndex;
            _goal = m.Goal;
            _taskRunning = true;
            if (!sameTask) _goalSent = false;
            long t = Client.Clock.NowNs();
            if (!robotAdapter) Client.Capture("goal", t, FrameData.Goal(m.Goal.X, m.Goal.Y));
            Vec3 position;
            Quat rotation;
            if (goalMarker != null)
            {
                Frame.ToUnity(m.Goal, out position, out rotation);
                goalMarker.position = new Vector3((float)position.X, goalMarker.position.y, (float)position.Z);
            }
            // A catch-up (this world joined mid-task) must not put anyone back at the start.
            if (!m.IsCatchUp)
            {
                Frame.ToUnity(m.Start, out position, out rotation);
                if (placeRobotAtStart && robot != null)
                {
                    robot.SetPositionAndRotation(new Vector3((float)position.X, robot.position.y, (float)position.Z), ToUnity(rotation));
                }
                if (participantRig != null && participantHead != null) PlaceParticipant(m.Start);
            }
            if (TaskStartedReceived != null) TaskStartedReceived(m);
            onTaskStarted.Invoke(m.TaskIndex, m.Name);
        }

        // Moves the rig so the head stands over the start and looks along its yaw: the rig, not
        // the camera, because the headset's tracking owns the camera's local pose.
        private void PlaceParticipant(MapPose start)
        {
            double headYaw = Frame.HeadYaw(ToQuat(participantHead.rotation));
            // A positive turn about Unity's +y is clockwise from above: map yaw goes down.
            float turn = (float)(-MapFrame.WrapAngle(start.Yaw - headYaw) * 180.0 / Math.PI);
            participantRig.RotateAround(participantHead.position, Vector3.up, turn);
            Vec3 target;
            Quat ignored;
            Frame.ToUnity(start, out target, out ignored);
            Vector3 head = participantHead.position;
            participantRig.position += new Vector3((float)target.X - head.x, 0f, (float)target.Z - head.z);
        }

        private void Freeze()
        {
            if (IsFrozen) return;
            IsFrozen = true;
            if (freezeTimeOnPause)
            {
                _savedTimeScale = Time.timeScale > 0 ? Time.timeScale : 1f;
                Time.timeScale = 0f;
            }
            onPaused.Invoke();
        }

        private void Unfreeze()
        {
            if (!IsFrozen) return;
            IsFrozen = false;
            if (freezeTimeOnPause) Time.timeScale = _savedTimeScale;
            if (overlay != null) overlay.HideAfterResume();
            onResumed.Invoke();
        }

        // ---------------------------------------------------------------------------- plumbing

        private MapFrame MapFrameFromScene()
        {
            if (mapOrigin == null) return MapFrame.UnityWorld;
            return new MapFrame(ToVec(mapOrigin.position), ToQuat(mapOrigin.rotation));
        }

        private void ReadCommandLine()
        {
            string[] args = Environment.GetCommandLineArgs();
            for (int k = 0; k + 1 < args.Length; k++)
            {
                if (args[k] == "-sean-together-url") serverUrl = args[k + 1];
                else if (args[k] == "-sean-together-token") deviceToken = args[k + 1];
            }
            string fromEnv = Environment.GetEnvironmentVariable("SEAN_TOGETHER_WORLD_TOKEN");
            if (!string.IsNullOrEmpty(fromEnv) && Array.IndexOf(args, "-sean-together-token") < 0) deviceToken = fromEnv;
        }

        private static Vec3 ToVec(Vector3 v) { return UnityMath.ToVec(v); }
        private static Quat ToQuat(Quaternion q) { return UnityMath.ToQuat(q); }
        private static Quaternion ToUnity(Quat q) { return UnityMath.ToUnity(q); }
    }

    /// <summary>Unity's vector types to the core's double-precision ones and back.</summary>
    public static class UnityMath
    {
        public static Vec3 ToVec(Vector3 v) { return new Vec3(v.x, v.y, v.z); }
        public static Quat ToQuat(Quaternion q) { return new Quat(q.x, q.y, q.z, q.w); }
        public static Quaternion ToUnity(Quat q) { return new Quaternion((float)q.X, (float)q.Y, (float)q.Z, (float)q.W); }
    }
}
