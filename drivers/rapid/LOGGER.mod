MODULE LOGGER

!***********************************************************************************************
! LOGGER.mod - streams the robot's pose and joints to one client, for the cell controller.
!
! Runs in its own task (not the motion task; needs the Multitasking option 623-1) next to
! SERVER.mod in T_ROB1, and needs PC Interface (616-1) or Socket Messaging (672-1) for sockets.
! It never reads from the socket. After a client connects it sends, alternately, every
! loggerWaitTime seconds:
!
!   # 0 <date> <time> <t> x y z q1 q2 q3 q4     x y z in mm, 1 decimal; quaternion, 3 decimals
!   # 1 <date> <time> <t> j1 j2 j3 j4 j5 j6     joint angles in degrees, 2 decimals
!
! <date> (YYYY-MM-DD) and <time> (HH:MM:SS) are the moment the logger started; <t> is the
! controller's clock in seconds since then (2 decimals). There is no terminator: each message
! starts with '#'. The pose is the TCP of SERVER's current tool in its current work object
! (the shared PERS currentTool / currentWobj).
!
! Change from upstream: a message never exceeds 80 characters (the RAPID string limit). When the
! values are large, the message is sent with fewer decimals rather than dropping the client.
!
! The stream is described in docs/protocols/open_abb.md (section 10); the PC emulator
! drivers/emulators/rapid_server.py sends the same messages in its default (SERVER.mod) flavour.
!***********************************************************************************************


!-----------------------------------------------------------------------------------------------
! CONFIGURATION (PERS: kept across restarts; the names shared with SERVER.mod are the same data)
!-----------------------------------------------------------------------------------------------

! Controller address, shared with SERVER.mod: "192.168.125.1" on a real controller's service
! port, "127.0.0.1" in RobotStudio's virtual controller. Edit it in one place; both tasks see it.
PERS string ipController := "192.168.125.1";

! TCP port of the logger stream.
PERS num loggerPort := 5001;

! Pause after each message, in seconds. 0.01 s gives up to about 50 messages of each kind per
! second on a real controller. Use 0.1 s on a virtual controller (RobotStudio), which cannot
! keep up with 0.01 s.
PERS num loggerWaitTime := 0.01;

! The motion task whose robot is reported (the task SERVER.mod runs in).
PERS string loggerMotionTask := "T_ROB1";

! Shared with SERVER.mod, which sets them (codes 6 and 7). The initial values must be the same
! in both modules: tool0-like and wobj0-like.
PERS tooldata currentTool := [TRUE,[[0,0,0],[1,0,0,0]],[0.001,[0,0,0.001],[1,0,0,0],0,0,0]];
PERS wobjdata currentWobj := [FALSE,TRUE,"",[[0,0,0],[1,0,0,0]],[[0,0,0],[1,0,0,0]]];


!-----------------------------------------------------------------------------------------------
! State
!-----------------------------------------------------------------------------------------------

CONST num MAX_LINE := 80;           ! the longest RAPID string, and so the longest message
CONST num CLOCK_LIMIT := 4000000;   ! restart the clock before it overflows (at about 4294967 s)

VAR socketdev loggerServer;         ! listening socket, open only while waiting for a client
VAR socketdev loggerClient;         ! the connected client
VAR string clientIp := "";
VAR clock loggerClock;              ! <t>
VAR string startDate := "";         ! <date>
VAR string startTime := "";         ! <time>


!===============================================================================================
! Main loop: wait for a client, stream to it until it leaves, start again.
!===============================================================================================
PROC main()
    StartLoggerClock;
    WHILE TRUE DO
        IF AcceptLoggerClient() THEN
            ! As upstream: a 0.5 s pause before the first message.
            WaitTime 0.5;
            StreamToClient;
        ENDIF
        SocketClose loggerClient;
        SocketClose loggerServer;
    ENDWHILE
ENDPROC


! Date and time of the start, and the clock <t> counts from that moment.
PROC StartLoggerClock()
    startDate := CDate();
    startTime := CTime();
    ClkReset loggerClock;
    ClkStart loggerClock;
ENDPROC


!-----------------------------------------------------------------------------------------------
! Open the listening socket and wait, without a time limit, for one client. The listening socket
! is closed once the client is accepted, so a second client is refused at once. Returns FALSE
! (after a 1 s pause) if the port cannot be opened; main then tries again.
!-----------------------------------------------------------------------------------------------
FUNC bool AcceptLoggerClient()
    SocketCreate loggerServer;
    SocketBind loggerServer, ipController, loggerPort;
    SocketListen loggerServer;
    SocketAccept loggerServer, loggerClient \ClientAddress:=clientIp \Time:=WAIT_MAX;
    SocketClose loggerServer;
    TPWrite "LOGGER: client " + clientIp + " connected";
    RETURN TRUE;
ERROR
    TPWrite "LOGGER: cannot listen on " + ipController + ", error " \Num:=ERRNO;
    SocketClose loggerClient;
    SocketClose loggerServer;
    WaitTime 1;
    RETURN FALSE;
ENDFUNC


!-----------------------------------------------------------------------------------------------
! Send a pose message, wait, send a joint message, wait, and so on until the client goes away
! (the next send fails). An empty message (values that cannot fit 80 characters even with the
! fewest decimals) is skipped.
!-----------------------------------------------------------------------------------------------
PROC StreamToClient()
    VAR string message;

    WHILE TRUE DO
        IF ClkRead(loggerClock) > CLOCK_LIMIT THEN
            ! After about 46 days: start date, time and <t> again instead of overflowing.
            StartLoggerClock;
        ENDIF

        message := CartesianMessage();
        IF message <> "" THEN
            SocketSend loggerClient \Str:=message;
        ENDIF
        WaitTime loggerWaitTime;

        message := JointMessage();
        IF message <> "" THEN
            SocketSend loggerClient \Str:=message;
        ENDIF
        WaitTime loggerWaitTime;
    ENDWHILE
ERROR
    ! The client closed the connection (ERR_SOCK_CLOSED) or another error: end this client;
    ! main closes the sockets and listens again. Nothing is retried.
    IF ERRNO = ERR_SOCK_CLOSED THEN
        TPWrite "LOGGER: client disconnected";
    ELSE
        TPWrite "LOGGER: stream ended by error " \Num:=ERRNO;
    ENDIF
    RETURN;
ENDPROC


!-----------------------------------------------------------------------------------------------
! Messages
!-----------------------------------------------------------------------------------------------

! "# 0 <date> <time> <t> x y z q1 q2 q3 q4". Normally x y z with 1 decimal, quaternion with 3,
! <t> with 2. If that would exceed 80 characters: x y z with 0 decimals, then the quaternion
! with 2, then <t> with 0; if it still does not fit, "" (nothing is sent this time).
FUNC string CartesianMessage()
    VAR robtarget tcpPose;
    VAR string message;
    VAR num t;
    VAR num posDec := 1;
    VAR num quatDec := 3;
    VAR num timeDec := 2;

    tcpPose := CRobT(\TaskName:=loggerMotionTask \Tool:=currentTool \WObj:=currentWobj);
    t := ClkRead(loggerClock);

    IF CartesianLength(tcpPose, t, posDec, quatDec, timeDec) > MAX_LINE THEN
        posDec := 0;
    ENDIF
    IF CartesianLength(tcpPose, t, posDec, quatDec, timeDec) > MAX_LINE THEN
        quatDec := 2;
    ENDIF
    IF CartesianLength(tcpPose, t, posDec, quatDec, timeDec) > MAX_LINE THEN
        timeDec := 0;
    ENDIF
    IF CartesianLength(tcpPose, t, posDec, quatDec, timeDec) > MAX_LINE THEN
        RETURN "";
    ENDIF

    ! Built piece by piece; it is now known to fit 80 characters.
    message := Header("0", t, timeDec);
    message := message + " " + NumToStr(tcpPose.trans.x, posDec);
    message := message + " " + NumToStr(tcpPose.trans.y, posDec);
    message := message + " " + NumToStr(tcpPose.trans.z, posDec);
    message := message + " " + NumToStr(tcpPose.rot.q1, quatDec);
    message := message + " " + NumToStr(tcpPose.rot.q2, quatDec);
    message := message + " " + NumToStr(tcpPose.rot.q3, quatDec);
    message := message + " " + NumToStr(tcpPose.rot.q4, quatDec);
    RETURN message;
ENDFUNC

! Length the Cartesian message would have with these decimals (computed without building it,
! so no string ever exceeds 80 characters).
FUNC num CartesianLength(robtarget tcpPose, num t, num posDec, num quatDec, num timeDec)
    VAR num total;

    total := HeaderLength(t, timeDec);
    total := total + 1 + StrLen(NumToStr(tcpPose.trans.x, posDec));
    total := total + 1 + StrLen(NumToStr(tcpPose.trans.y, posDec));
    total := total + 1 + StrLen(NumToStr(tcpPose.trans.z, posDec));
    total := total + 1 + StrLen(NumToStr(tcpPose.rot.q1, quatDec));
    total := total + 1 + StrLen(NumToStr(tcpPose.rot.q2, quatDec));
    total := total + 1 + StrLen(NumToStr(tcpPose.rot.q3, quatDec));
    total := total + 1 + StrLen(NumToStr(tcpPose.rot.q4, quatDec));
    RETURN total;
ENDFUNC

! "# 1 <date> <time> <t> j1 j2 j3 j4 j5 j6". Normally joints with 2 decimals and <t> with 2. If
! that would exceed 80 characters: joints with 1 decimal, then <t> with 0; if it still does not
! fit, "".
FUNC string JointMessage()
    VAR jointtarget joints;
    VAR string message;
    VAR num t;
    VAR num jointDec := 2;
    VAR num timeDec := 2;

    joints := CJointT(\TaskName:=loggerMotionTask);
    t := ClkRead(loggerClock);

    IF JointLength(joints, t, jointDec, timeDec) > MAX_LINE THEN
        jointDec := 1;
    ENDIF
    IF JointLength(joints, t, jointDec, timeDec) > MAX_LINE THEN
        timeDec := 0;
    ENDIF
    IF JointLength(joints, t, jointDec, timeDec) > MAX_LINE THEN
        RETURN "";
    ENDIF

    message := Header("1", t, timeDec);
    message := message + " " + NumToStr(joints.robax.rax_1, jointDec);
    message := message + " " + NumToStr(joints.robax.rax_2, jointDec);
    message := message + " " + NumToStr(joints.robax.rax_3, jointDec);
    message := message + " " + NumToStr(joints.robax.rax_4, jointDec);
    message := message + " " + NumToStr(joints.robax.rax_5, jointDec);
    message := message + " " + NumToStr(joints.robax.rax_6, jointDec);
    RETURN message;
ENDFUNC

FUNC num JointLength(jointtarget joints, num t, num jointDec, num timeDec)
    VAR num total;

    total := HeaderLength(t, timeDec);
    total := total + 1 + StrLen(NumToStr(joints.robax.rax_1, jointDec));
    total := total + 1 + StrLen(NumToStr(joints.robax.rax_2, jointDec));
    total := total + 1 + StrLen(NumToStr(joints.robax.rax_3, jointDec));
    total := total + 1 + StrLen(NumToStr(joints.robax.rax_4, jointDec));
    total := total + 1 + StrLen(NumToStr(joints.robax.rax_5, jointDec));
    total := total + 1 + StrLen(NumToStr(joints.robax.rax_6, jointDec));
    RETURN total;
ENDFUNC

! "# <kind> <date> <time> <t>" (no trailing space).
FUNC string Header(string kind, num t, num timeDec)
    RETURN "# " + kind + " " + startDate + " " + startTime + " " + NumToStr(t, timeDec);
ENDFUNC

FUNC num HeaderLength(num t, num timeDec)
    ! "# " + one-character kind + " " + date + " " + time + " " + <t>
    RETURN 4 + StrLen(startDate) + 1 + StrLen(startTime) + 1 + StrLen(NumToStr(t, timeDec));
ENDFUNC

ENDMODULE
