MODULE SERVER

!***********************************************************************************************
! SERVER.mod - the cell controller's RAPID socket server for the ABB motion task (T_ROB1).
!
! It speaks the open_abb protocol (described in docs/protocols/open_abb.md; setting up the
! controller: drivers/rapid/README.md), so every client written for the upstream open_abb
! SERVER.mod keeps working:
!
!   request : <code> <p1> <p2> ... <pn> #     every parameter followed by one space, '#' last
!   reply   : <code> <ok> <data>              ok = 1 (done) or 0 (refused); no terminator
!
! Codes: 0 ping, 1 move linear, 2 move joints, 3 read pose, 4 read joints, 5 read the stored
! external axes, 6 set tool, 7 set work object, 8 set speed, 9 set zone, 30-33 point buffer,
! 34 move external axes, 35/36 circular move, 98 robot info, 99 end the session.
! This project adds 97 (set a digital output) and 96 (read a digital input).
!
! Written for RobotWare 6. Needs the option PC Interface (616-1) or Socket Messaging (672-1).
! The behaviours this file assumes but which have not been checked on a controller are listed in
! drivers/rapid/README.md ("Untested assumptions"); check them in RobotStudio before production.
!
! Every place where a request is refused (reply "<code> 0 ") carries a comment
!   ! REFUSE: <tag> - <what>
! directly above the statement or condition that refuses. The PC emulator of this server
! (drivers/emulators/rapid_server.py) must refuse the same requests; the test
! tests/drivers/emulators/test_server_mod_twin.py reads these markers (and the CASE codes and
! parameter counts of HandleRequest) and checks each against the emulator. When you add a code
! or a refusal, add its marker; the test then asks for its twin in the emulator.
!***********************************************************************************************


!-----------------------------------------------------------------------------------------------
! CONFIGURATION - edit these before loading the module (or later in Program Data).
! They are PERS, so the controller keeps the values across restarts, and the LOGGER task, which
! declares the same names, shares them.
!-----------------------------------------------------------------------------------------------

! The controller address the server listens on.
!   "192.168.125.1" : the service port of a real IRC5 controller (the default here).
!   "127.0.0.1"     : use this in RobotStudio's virtual controller, with the PC program running
!                     on the same computer.
!   On a real cell connected through the controller's public (WAN) port, put that port's address.
PERS string ipController := "192.168.125.1";

! TCP port of the motion server. The logger (LOGGER.mod) uses loggerPort, 5001 by default.
PERS num serverPort := 5000;

! Digital I/O by index. Request 97 <value> <n> sets the output named doNames{n+1}, request
! 96 <n> reads the input named diNames{n+1} (RAPID arrays start at 1, protocol indices at 0).
! Put the names of the signals exactly as they appear in the controller's I/O configuration,
! e.g. the vacuum generator's output and the vacuum switch's input of each tool, at the index the
! cell profile gives as the tool's vacuum_output / vacuum_input. An empty string "" means "no
! signal at this index". A name that does not exist is reported on the FlexPendant at start-up
! and its index then refuses requests (reply "97 0 " / "96 0 ") instead of stopping the program.
! Index 0 need not name a signal: the PC driver reads input 0 ("96 0 #") once after connecting
! only to report it ("digital_io" in "cell robot ping"); a refusal there stops nothing. Before a
! recipe moves anything, the cell reads the very inputs its tools name.
PERS string doNames{8} := ["doVacuum0","doVacuum1","doVacuum2","doVacuum3",
                           "doVacuum4","doVacuum5","doVacuum6","doVacuum7"];
PERS string diNames{8} := ["diVacuum0","diVacuum1","diVacuum2","diVacuum3",
                           "diVacuum4","diVacuum5","diVacuum6","diVacuum7"];

! Tool and work object of every move and pose reading. PERS so that the LOGGER task reports the
! pose in the same frames. Reset to tool0 / wobj0 equivalents at every program start (PP to main).
PERS tooldata currentTool := [TRUE,[[0,0,0],[1,0,0,0]],[0.001,[0,0,0.001],[1,0,0,0],0,0,0]];
PERS wobjdata currentWobj := [FALSE,TRUE,"",[[0,0,0],[1,0,0,0]],[[0,0,0],[1,0,0,0]]];


!-----------------------------------------------------------------------------------------------
! Constants
!-----------------------------------------------------------------------------------------------

CONST num SERVER_OK := 1;          ! reply "ok" field: the request was accepted and carried out
CONST num SERVER_BAD_MSG := 0;     ! reply "ok" field: the request was refused, nothing happened
CONST num MAX_LINE := 80;          ! the longest RAPID string, and so the longest reply
CONST num MAX_DATA := 75;          ! the longest data part: 80 minus "NN N " for a two-digit code
CONST num MAX_PARAMS := 10;        ! size of the params array below
CONST num MAX_IO := 8;             ! size of doNames / diNames
CONST num BUFFER_SIZE := 512;      ! size of the point buffer below


!-----------------------------------------------------------------------------------------------
! Sockets and the request being handled
!-----------------------------------------------------------------------------------------------

VAR socketdev serverSocket;        ! listening socket, open only while waiting for a client
VAR socketdev clientSocket;        ! the connected client
VAR string clientIp := "";         ! its address, shown on the FlexPendant

VAR string receivedString := "";   ! one request as received (at most 80 characters)
VAR num instructionCode := 0;      ! code of the last request whose code could be read
VAR num params{10};                ! the request's parameters
VAR num nParams := -1;             ! how many; -1 when the request is malformed
VAR num ok := SERVER_BAD_MSG;      ! the reply's ok field
VAR string replyData := "";        ! the reply's data part, built with AddField
VAR bool replyTooLong := FALSE;    ! a field did not fit: the request is answered with ok 0
VAR string replyString := "";      ! the whole reply, sent in one SocketSend

! TRUE when the request just handled ends the session (code 99): no reply is sent and the server
! drops the client and waits for a new one. It is set back to FALSE for every request and at the
! start of every session. (Upstream issue #14, fixed upstream: old upstream revisions set this flag
! on their error-path reconnect and never cleared it, so the new client's first request was never
! answered. PR #15 fixed it on the fuerte-devel branch, the upstream reference; only the older
! master and repo_reorg branches still have the bug. This server never had it.)
VAR bool reconnected := FALSE;


!-----------------------------------------------------------------------------------------------
! Motion state (kept across sessions, reset at program start by InitDefaults)
!-----------------------------------------------------------------------------------------------

VAR speeddata currentSpeed;
VAR zonedata currentZone;
VAR extjoint externalAxis;         ! external-axis values used in every target (code 34 sets them)

VAR robtarget bufferTargets{512};  ! the point buffer of codes 30-33
VAR speeddata bufferSpeeds{512};   ! each point keeps the speed current when it was added
VAR num bufferCount := 0;

VAR robtarget circPoint;           ! the circle point of code 35, used by code 36
VAR bool circPointSet := FALSE;


!-----------------------------------------------------------------------------------------------
! Digital I/O: signal variables bound at start-up (AliasIO) to the names in doNames / diNames.
! AliasIO needs signal variables declared in a module, so there is one per index.
!-----------------------------------------------------------------------------------------------

VAR signaldo doSig1;
VAR signaldo doSig2;
VAR signaldo doSig3;
VAR signaldo doSig4;
VAR signaldo doSig5;
VAR signaldo doSig6;
VAR signaldo doSig7;
VAR signaldo doSig8;
VAR signaldi diSig1;
VAR signaldi diSig2;
VAR signaldi diSig3;
VAR signaldi diSig4;
VAR signaldi diSig5;
VAR signaldi diSig6;
VAR signaldi diSig7;
VAR signaldi diSig8;
VAR bool doBound{8};               ! TRUE when doSig<n> is bound to doNames{n}
VAR bool diBound{8};               ! TRUE when diSig<n> is bound to diNames{n}


!===============================================================================================
! Main loop: wait for a client, serve it until it leaves, start again. Nothing here ever repeats
! a request on another client's connection (the upstream server's RETRY could replay a move).
!===============================================================================================
PROC main()
    InitDefaults;
    BindIoSignals;
    WHILE TRUE DO
        IF AcceptClient() THEN
            ! As upstream: the first reply comes at least 0.5 s after the connection. The
            ! client may send at once; its request waits in the socket.
            WaitTime 0.5;
            ServeClient;
        ENDIF
        SocketClose clientSocket;
        SocketClose serverSocket;
    ENDWHILE
ENDPROC


!-----------------------------------------------------------------------------------------------
! Default tool, work object, speed, zone and motion settings. Runs once per program start, so a
! program restart (PP to main) resets them; clients set them again after every connect.
!-----------------------------------------------------------------------------------------------
PROC InitDefaults()
    VAR jointtarget startJoints;

    ! tool0-like: identity tool frame, 0.001 kg load at [0,0,0.001]
    currentTool := [TRUE,[[0,0,0],[1,0,0,0]],[0.001,[0,0,0.001],[1,0,0,0],0,0,0]];
    ! wobj0-like: identity user and object frames, robot holds no work object
    currentWobj := [FALSE,TRUE,"",[[0,0,0],[1,0,0,0]],[[0,0,0],[1,0,0,0]]];
    ! 100 mm/s, 50 deg/s, external axes 0
    currentSpeed := [100,50,0,0];
    ! about z0: fly-by with 0.3 mm / 0.03 deg zones
    currentZone := [FALSE,0.3,0.3,0.3,0.03,0.3,0.03];

    ! The external axes stay where they are until a code 34 says otherwise. Absent axes read 9E9.
    startJoints := CJointT();
    externalAxis := startJoints.extax;

    bufferCount := 0;
    circPointSet := FALSE;
    instructionCode := 0;
    nParams := -1;
    FOR i FROM 1 TO MAX_PARAMS DO
        params{i} := 0;
    ENDFOR

    ! Linear moves do not enforce the robot configuration; near a wrist singularity the
    ! controller may reorient the wrist.
    ConfL \Off;
    SingArea \Wrist;
ENDPROC


!-----------------------------------------------------------------------------------------------
! Open the listening socket and wait, without a time limit, for one client. The listening socket
! is closed as soon as the client is accepted, so a second client is refused at once instead of
! waiting unanswered in the backlog. Returns FALSE (after a 1 s pause) if the port cannot be
! opened, and main tries again.
!-----------------------------------------------------------------------------------------------
FUNC bool AcceptClient()
    SocketCreate serverSocket;
    SocketBind serverSocket, ipController, serverPort;
    SocketListen serverSocket;
    TPWrite "SERVER: waiting for a client on port " + NumToStr(serverPort, 0);
    SocketAccept serverSocket, clientSocket \ClientAddress:=clientIp \Time:=WAIT_MAX;
    SocketClose serverSocket;
    TPWrite "SERVER: client " + clientIp + " connected";
    RETURN TRUE;
ERROR
    ! Typically the address is wrong (ipController) or the port is still in use.
    TPWrite "SERVER: cannot listen on " + ipController + ", error " \Num:=ERRNO;
    SocketClose clientSocket;
    SocketClose serverSocket;
    WaitTime 1;
    RETURN FALSE;
ENDFUNC


!-----------------------------------------------------------------------------------------------
! One session: receive a request, handle it, send its reply, until the client sends 99 or the
! connection is lost. One receive is one request (the protocol's lock-step).
!-----------------------------------------------------------------------------------------------
PROC ServeClient()
    reconnected := FALSE;
    WHILE NOT reconnected DO
        SocketReceive clientSocket \Str:=receivedString \Time:=WAIT_MAX;
        HandleRequest receivedString;
        IF NOT reconnected THEN
            SocketSend clientSocket \Str:=replyString;
        ENDIF
    ENDWHILE
    TPWrite "SERVER: client closed the session (99)";
ERROR
    ! The client closed the connection (ERR_SOCK_CLOSED) or the network failed. End the session;
    ! main closes both sockets and listens again. The request is not retried.
    IF ERRNO = ERR_SOCK_CLOSED THEN
        TPWrite "SERVER: client disconnected";
    ELSE
        TPWrite "SERVER: session ended by error " \Num:=ERRNO;
    ENDIF
    RETURN;
ENDPROC


!-----------------------------------------------------------------------------------------------
! Handle one request and leave its reply in replyString. A parameter count that does not fit the
! code, a value that cannot be used, or an unknown code gives "<code> 0 " and does nothing.
!-----------------------------------------------------------------------------------------------
PROC HandleRequest(string request)
    VAR robtarget target;
    VAR jointtarget joints;
    VAR tooldata newTool;
    VAR wobjdata newWobj;
    VAR zonedata newZone;
    VAR num ioValue;
    VAR num ioIndex;

    ok := SERVER_BAD_MSG;
    replyData := "";
    replyTooLong := FALSE;
    reconnected := FALSE;

    ParseRequest request;

    ! A malformed request (no '#', unreadable code, unreadable or too many parameters) executes
    ! nothing; the reply echoes the last readable code with ok 0, as upstream does.
    IF nParams >= 0 THEN
        TEST instructionCode

        CASE 0:
            ! Ping
            IF nParams = 0 THEN
                ok := SERVER_OK;
            ENDIF

        CASE 1:
            ! Linear move to x y z q1 q2 q3 q4 (TCP of the current tool in the current work
            ! object). The reply is sent when MoveL returns.
            IF nParams = 7 THEN
                ! REFUSE: 1-orient - a target quaternion far from unit length
                IF UsableOrient(params{4}, params{5}, params{6}, params{7}) THEN
                    target := ParamsToTarget();
                    MoveL target, currentSpeed, currentZone, currentTool \WObj:=currentWobj;
                    ok := SERVER_OK;
                ENDIF
            ENDIF

        CASE 2:
            ! Joint move to j1..j6 (degrees); the external axes go to the stored values.
            IF nParams = 6 THEN
                joints.robax.rax_1 := params{1};
                joints.robax.rax_2 := params{2};
                joints.robax.rax_3 := params{3};
                joints.robax.rax_4 := params{4};
                joints.robax.rax_5 := params{5};
                joints.robax.rax_6 := params{6};
                joints.extax := externalAxis;
                MoveAbsJ joints, currentSpeed, currentZone, currentTool \WObj:=currentWobj;
                ok := SERVER_OK;
            ENDIF

        CASE 3:
            ! Current TCP pose: x y z with 2 decimals, quaternion with 3.
            IF nParams = 0 THEN
                target := CRobT(\Tool:=currentTool \WObj:=currentWobj);
                AddField NumToStr(target.trans.x, 2);
                AddField NumToStr(target.trans.y, 2);
                AddField NumToStr(target.trans.z, 2);
                AddField NumToStr(target.rot.q1, 3);
                AddField NumToStr(target.rot.q2, 3);
                AddField NumToStr(target.rot.q3, 3);
                AddField NumToStr(target.rot.q4, 3);
                ok := SERVER_OK;
            ENDIF

        CASE 4:
            ! Current joint angles, 2 decimals.
            IF nParams = 0 THEN
                joints := CJointT();
                AddField NumToStr(joints.robax.rax_1, 2);
                AddField NumToStr(joints.robax.rax_2, 2);
                AddField NumToStr(joints.robax.rax_3, 2);
                AddField NumToStr(joints.robax.rax_4, 2);
                AddField NumToStr(joints.robax.rax_5, 2);
                AddField NumToStr(joints.robax.rax_6, 2);
                ok := SERVER_OK;
            ENDIF

        CASE 5:
            ! The stored external-axis values (not a measurement), 2 decimals, each cut to 8
            ! characters when longer, as upstream (absent axes, 9E9, come out as about 90000000).
            IF nParams = 0 THEN
                AddField AxisText(externalAxis.eax_a);
                AddField AxisText(externalAxis.eax_b);
                AddField AxisText(externalAxis.eax_c);
                AddField AxisText(externalAxis.eax_d);
                AddField AxisText(externalAxis.eax_e);
                AddField AxisText(externalAxis.eax_f);
                ok := SERVER_OK;
            ENDIF

        CASE 6:
            ! Tool frame x y z q1..q4 relative to the flange. Load stays 0.001 kg at [0,0,0.001].
            ! The whole tool is assigned at once so that the LOGGER task never reads half of it.
            IF nParams = 7 THEN
                ! REFUSE: 6-orient - a tool quaternion far from unit length
                IF UsableOrient(params{4}, params{5}, params{6}, params{7}) THEN
                    newTool := [TRUE,[[0,0,0],[1,0,0,0]],[0.001,[0,0,0.001],[1,0,0,0],0,0,0]];
                    newTool.tframe.trans.x := params{1};
                    newTool.tframe.trans.y := params{2};
                    newTool.tframe.trans.z := params{3};
                    newTool.tframe.rot.q1 := params{4};
                    newTool.tframe.rot.q2 := params{5};
                    newTool.tframe.rot.q3 := params{6};
                    newTool.tframe.rot.q4 := params{7};
                    currentTool := newTool;
                    ok := SERVER_OK;
                ENDIF
            ENDIF

        CASE 7:
            ! Work object: object frame x y z q1..q4 in the robot's base/world frame; the user
            ! frame stays identity.
            IF nParams = 7 THEN
                ! REFUSE: 7-orient - a work object quaternion far from unit length
                IF UsableOrient(params{4}, params{5}, params{6}, params{7}) THEN
                    newWobj := [FALSE,TRUE,"",[[0,0,0],[1,0,0,0]],[[0,0,0],[1,0,0,0]]];
                    newWobj.oframe.trans.x := params{1};
                    newWobj.oframe.trans.y := params{2};
                    newWobj.oframe.trans.z := params{3};
                    newWobj.oframe.rot.q1 := params{4};
                    newWobj.oframe.rot.q2 := params{5};
                    newWobj.oframe.rot.q3 := params{6};
                    newWobj.oframe.rot.q4 := params{7};
                    currentWobj := newWobj;
                    ok := SERVER_OK;
                ENDIF
            ENDIF

        CASE 8:
            ! Speed: v_tcp v_ori v_leax v_reax, or only v_tcp v_ori. A zero or negative TCP or
            ! orientation speed is refused here instead of failing at the next move.
            IF nParams = 4 OR nParams = 2 THEN
                ! REFUSE: 8-speed - a TCP or orientation speed of 0 or less
                IF params{1} > 0 AND params{2} > 0 THEN
                    IF nParams = 2 THEN
                        currentSpeed.v_tcp := params{1};
                        currentSpeed.v_ori := params{2};
                        ok := SERVER_OK;
                    ! REFUSE: 8-axis-speed - a negative external-axis speed
                    ELSEIF params{3} >= 0 AND params{4} >= 0 THEN
                        currentSpeed.v_tcp := params{1};
                        currentSpeed.v_ori := params{2};
                        currentSpeed.v_leax := params{3};
                        currentSpeed.v_reax := params{4};
                        ok := SERVER_OK;
                    ENDIF
                ENDIF
            ENDIF

        CASE 9:
            ! Zone: fine pzone_tcp pzone_ori zone_ori. fine = 1 is a fine point (the three
            ! values become 0); anything else is a fly-by zone with the three values (mm, mm,
            ! deg). The other zone fields stay 0.3 mm / 0.3 mm / 0.03 deg.
            IF nParams = 4 THEN
                IF params{1} = 1 THEN
                    currentZone := [TRUE,0,0,0.3,0,0.3,0.03];
                    ok := SERVER_OK;
                ! REFUSE: 9-zone - a negative zone size of a fly-by zone
                ELSEIF params{2} >= 0 AND params{3} >= 0 AND params{4} >= 0 THEN
                    newZone := [FALSE,0.3,0.3,0.3,0.03,0.3,0.03];
                    newZone.pzone_tcp := params{2};
                    newZone.pzone_ori := params{3};
                    newZone.zone_ori := params{4};
                    currentZone := newZone;
                    ok := SERVER_OK;
                ENDIF
            ENDIF

        CASE 30:
            ! Add a point (as code 1) with the current speed to the buffer. When the buffer is
            ! full the point is refused with ok 0 (upstream dropped it and still said ok 1).
            IF nParams = 7 THEN
                ! REFUSE: 30-full - the buffer already holds BUFFER_SIZE points
                ! REFUSE: 30-orient - a point quaternion far from unit length
                IF bufferCount < BUFFER_SIZE AND UsableOrient(params{4}, params{5}, params{6}, params{7}) THEN
                    bufferCount := bufferCount + 1;
                    bufferTargets{bufferCount} := ParamsToTarget();
                    bufferSpeeds{bufferCount} := currentSpeed;
                    ok := SERVER_OK;
                ENDIF
            ENDIF

        CASE 31:
            ! Empty the buffer.
            IF nParams = 0 THEN
                bufferCount := 0;
                ok := SERVER_OK;
            ENDIF

        CASE 32:
            ! Number of points in the buffer (printed with 2 decimals, as upstream).
            IF nParams = 0 THEN
                AddField NumToStr(bufferCount, 2);
                ok := SERVER_OK;
            ENDIF

        CASE 33:
            ! Move through the buffer with each point's speed and the current zone, tool and
            ! work object. The buffer is kept. Empty buffer: answered at once.
            IF nParams = 0 THEN
                FOR i FROM 1 TO bufferCount DO
                    MoveL bufferTargets{i}, bufferSpeeds{i}, currentZone, currentTool \WObj:=currentWobj;
                ENDFOR
                ok := SERVER_OK;
            ENDIF

        CASE 34:
            ! Store new external-axis values and move the external axes there; the robot joints
            ! stay where they are.
            IF nParams = 6 THEN
                externalAxis.eax_a := params{1};
                externalAxis.eax_b := params{2};
                externalAxis.eax_c := params{3};
                externalAxis.eax_d := params{4};
                externalAxis.eax_e := params{5};
                externalAxis.eax_f := params{6};
                joints := CJointT();
                joints.extax := externalAxis;
                MoveAbsJ joints, currentSpeed, currentZone, currentTool \WObj:=currentWobj;
                ok := SERVER_OK;
            ENDIF

        CASE 35:
            ! Store the circle point (as code 1) for the next code 36. No motion.
            IF nParams = 7 THEN
                ! REFUSE: 35-orient - a circle point quaternion far from unit length
                IF UsableOrient(params{4}, params{5}, params{6}, params{7}) THEN
                    circPoint := ParamsToTarget();
                    circPointSet := TRUE;
                    ok := SERVER_OK;
                ENDIF
            ENDIF

        CASE 36:
            ! Circular move through the stored circle point to this target. Refused when no
            ! circle point has been stored since the program started.
            IF nParams = 7 THEN
                ! REFUSE: 36-no-circle-point - no code 35 since the program started
                ! REFUSE: 36-orient - a target quaternion far from unit length
                IF circPointSet AND UsableOrient(params{4}, params{5}, params{6}, params{7}) THEN
                    target := ParamsToTarget();
                    MoveC circPoint, target, currentSpeed, currentZone, currentTool \WObj:=currentWobj;
                    ok := SERVER_OK;
                ENDIF
            ENDIF

        CASE 96:
            ! Read a digital input: 96 [<index>] #  ->  96 1 <0/1>. Index 0 when omitted.
            IF nParams = 0 OR nParams = 1 THEN
                ioIndex := 0;
                IF nParams = 1 THEN
                    ioIndex := params{1};
                ENDIF
                ! REFUSE: 96-index - an input index that IoIndexOk refuses
                IF IoIndexOk(ioIndex, FALSE) THEN
                    AddField NumToStr(ReadDiSlot(ioIndex + 1), 0);
                    ok := SERVER_OK;
                ENDIF
            ENDIF

        CASE 97:
            ! Set a digital output: 97 <value 0/1> [<index>] #  ->  97 1 . Index 0 when omitted.
            ! Outputs are never changed by a disconnect: the vacuum holds its part until a
            ! client switches it off.
            IF nParams = 1 OR nParams = 2 THEN
                ioValue := params{1};
                ioIndex := 0;
                IF nParams = 2 THEN
                    ioIndex := params{2};
                ENDIF
                ! REFUSE: 97-value - a value other than 0 or 1
                IF ioValue = 0 OR ioValue = 1 THEN
                    ! REFUSE: 97-index - an output index that IoIndexOk refuses
                    IF IoIndexOk(ioIndex, TRUE) THEN
                        SetDoSlot ioIndex + 1, ioValue;
                        ok := SERVER_OK;
                    ENDIF
                ENDIF
            ENDIF

        CASE 98:
            ! Robot information: <serial>*<RobotWare version>*<robot type>, cut to fit 80
            ! characters.
            IF nParams = 0 THEN
                AddField SystemInfo();
                ok := SERVER_OK;
            ENDIF

        CASE 99:
            ! End of session: no reply; main closes the connection and waits for a new client.
            IF nParams = 0 THEN
                reconnected := TRUE;
                ok := SERVER_OK;
            ENDIF

        DEFAULT:
            ! Unknown code (or a code that is not a whole number): refused.
            ! REFUSE: unknown-code - a code this server does not know
            ok := SERVER_BAD_MSG;
        ENDTEST
    ENDIF

    ! A reply that would not fit 80 characters is replaced by a refusal (upstream dropped the
    ! connection). The request has been carried out all the same if it was a command.
    ! REFUSE: reply-too-long - the reply data would not fit MAX_DATA characters
    IF replyTooLong THEN
        ok := SERVER_BAD_MSG;
        replyData := "";
    ENDIF
    replyString := ReplyText(instructionCode, ok, replyData);
ERROR
    ! Any runtime error while handling the request (e.g. a motion error the controller lets the
    ! program handle, or a signal whose I/O device is not running) refuses the request with
    ! "<code> 0 " on the same connection. The session goes on; nothing is retried.
    ! REFUSE: runtime-error - a runtime error while the request is handled
    TPWrite "SERVER: request failed, error " \Num:=ERRNO;
    ok := SERVER_BAD_MSG;
    replyData := "";
    replyString := ReplyText(instructionCode, ok, "");
    RETURN;
ENDPROC


!-----------------------------------------------------------------------------------------------
! Request parsing. Rules (as upstream, so clients see the same replies):
!  - the first '#' ends the request; anything after it is ignored;
!  - the code is the text before the first space, read as a number; if it cannot be read (or
!    there is no '#') the request is malformed and instructionCode keeps the last code;
!  - every following run of characters that ends with a space before the '#' is a parameter;
!    text between the last space and the '#' (as in "7#") is not a parameter.
! Changed from upstream, so that ok = 1 always means the request was read completely: an empty
! or unreadable parameter, or more than 10 parameters, makes the whole request malformed (upstream
! used the previous request's value for an unreadable one and dropped the connection at 11).
! Result: instructionCode, nParams (-1 when malformed) and params{1..nParams}.
!-----------------------------------------------------------------------------------------------
PROC ParseRequest(string request)
    VAR num len;
    VAR num hashPos;
    VAR num spacePos;
    VAR num tokenStart;
    VAR num tokenEnd;
    VAR num count;
    VAR num tokenValue;
    VAR bool allRead;
    VAR string token;

    nParams := -1;
    len := StrLen(request);
    IF len = 0 THEN
        ! REFUSE: empty-request - nothing received (no client sends this: a receive returns data)
        RETURN;
    ENDIF

    ! StrFind returns len + 1 when the character is not there.
    hashPos := StrFind(request, 1, "#");
    IF hashPos > len THEN
        ! REFUSE: no-hash - no '#' in the request
        RETURN;
    ENDIF

    ! The code token ends at the first space. No space, a leading space, or a first space after
    ! the '#' (the token would contain the '#') means the code cannot be read.
    spacePos := StrFind(request, 1, " ");
    IF spacePos = 1 OR spacePos > hashPos THEN
        ! REFUSE: leading-space - the request starts with a space
        ! REFUSE: no-code-token - no space before the '#' ends the code
        RETURN;
    ENDIF
    token := StrPart(request, 1, spacePos - 1);
    IF NOT StrToVal(token, tokenValue) THEN
        ! REFUSE: unreadable-code - the code is not a RAPID number
        RETURN;
    ENDIF
    instructionCode := tokenValue;

    ! Parameters between the code and the '#'.
    count := 0;
    allRead := TRUE;
    tokenStart := spacePos + 1;
    WHILE tokenStart < hashPos DO
        tokenEnd := StrFind(request, tokenStart, " ");
        IF tokenEnd > hashPos THEN
            ! No space before the '#': the rest is not a parameter.
            tokenStart := hashPos;
        ELSE
            count := count + 1;
            IF count > MAX_PARAMS THEN
                ! REFUSE: too-many-params - more than MAX_PARAMS parameters
                allRead := FALSE;
            ELSEIF tokenEnd = tokenStart THEN
                ! Two spaces in a row: an empty parameter.
                ! REFUSE: empty-param - an empty parameter (two spaces in a row)
                allRead := FALSE;
            ELSE
                token := StrPart(request, tokenStart, tokenEnd - tokenStart);
                IF StrToVal(token, tokenValue) THEN
                    params{count} := tokenValue;
                ELSE
                    ! REFUSE: unreadable-param - a parameter that is not a RAPID number
                    allRead := FALSE;
                ENDIF
            ENDIF
            tokenStart := tokenEnd + 1;
        ENDIF
    ENDWHILE

    IF allRead THEN
        nParams := count;
    ENDIF
ENDPROC


!-----------------------------------------------------------------------------------------------
! Reply building
!-----------------------------------------------------------------------------------------------

! Append one field to replyData, separated by a space, if the data stays within MAX_DATA
! characters; otherwise note that the reply does not fit (no string ever exceeds 80 characters).
PROC AddField(string field)
    VAR num needed;

    needed := StrLen(field);
    IF replyData <> "" THEN
        needed := needed + 1;
    ENDIF
    IF StrLen(replyData) + needed > MAX_DATA THEN
        replyTooLong := TRUE;
    ELSEIF replyData = "" THEN
        replyData := field;
    ELSE
        replyData := replyData + " " + field;
    ENDIF
ENDPROC

! "<code> <ok> <data>": the code with 0 decimals, so "03" is echoed as "3". With no data the
! reply ends with a space ("1 1 "), as upstream. A reply that would be longer than 80
! characters becomes "<code> 0 " (a guard only: AddField keeps the data of every known code
! within MAX_DATA, so no request gets here; hence no REFUSE marker).
FUNC string ReplyText(num code, num okFlag, string data)
    VAR string head;

    head := NumToStr(code, 0) + " " + NumToStr(okFlag, 0) + " ";
    IF StrLen(head) + StrLen(data) > MAX_LINE THEN
        RETURN NumToStr(code, 0) + " " + NumToStr(SERVER_BAD_MSG, 0) + " ";
    ENDIF
    RETURN head + data;
ENDFUNC

! One external-axis value for code 5: 2 decimals, cut to its first 8 characters only when it is
! longer (upstream always cut, which failed on short values such as "0.00").
FUNC string AxisText(num axisValue)
    VAR string text;

    text := NumToStr(axisValue, 2);
    IF StrLen(text) > 8 THEN
        text := StrPart(text, 1, 8);
    ENDIF
    RETURN text;
ENDFUNC

! Serial number, RobotWare version and robot type joined by '*', cut so that it fits MAX_DATA.
FUNC string SystemInfo()
    VAR string info;

    info := ClipJoin(GetSysInfo(\SerialNo), "*");
    info := ClipJoin(info, GetSysInfo(\SWVersion));
    info := ClipJoin(info, "*");
    info := ClipJoin(info, GetSysInfo(\RobotType));
    RETURN info;
ENDFUNC

! head + tail, with tail cut so that the result is at most MAX_DATA characters.
FUNC string ClipJoin(string head, string tail)
    VAR num room;

    room := MAX_DATA - StrLen(head);
    IF room <= 0 OR StrLen(tail) = 0 THEN
        RETURN head;
    ELSEIF StrLen(tail) > room THEN
        RETURN head + StrPart(tail, 1, room);
    ENDIF
    RETURN head + tail;
ENDFUNC


!-----------------------------------------------------------------------------------------------
! Targets and checks
!-----------------------------------------------------------------------------------------------

! The Cartesian target in params{1..7}: configuration [0,0,0,0] (ConfL \Off does not enforce it)
! and the stored external-axis values.
FUNC robtarget ParamsToTarget()
    VAR robtarget target;

    target.trans.x := params{1};
    target.trans.y := params{2};
    target.trans.z := params{3};
    target.rot.q1 := params{4};
    target.rot.q2 := params{5};
    target.rot.q3 := params{6};
    target.rot.q4 := params{7};
    target.robconf := [0,0,0,0];
    target.extax := externalAxis;
    RETURN target;
ENDFUNC

! A quaternion the controller can use: its squared norm within 0.1 of 1 (the controller
! normalises small deviations itself). A far-off quaternion is refused with ok 0 here; upstream
! accepted it and the move then stopped the program.
FUNC bool UsableOrient(num q1, num q2, num q3, num q4)
    RETURN Abs(q1 * q1 + q2 * q2 + q3 * q3 + q4 * q4 - 1) <= 0.1;
ENDFUNC


!-----------------------------------------------------------------------------------------------
! Digital I/O
!-----------------------------------------------------------------------------------------------

! Bind every configured name to its signal variable. A name that is empty, unknown to the I/O
! configuration, or of the wrong type (a DI name in doNames) leaves its index unbound: requests
! for it are refused with ok 0. Change doNames / diNames, then restart the program (PP to main).
PROC BindIoSignals()
    FOR i FROM 1 TO MAX_IO DO
        doBound{i} := BindDo(i);
        diBound{i} := BindDi(i);
    ENDFOR
ENDPROC

FUNC bool BindDo(num slot)
    VAR string signalName;

    signalName := doNames{slot};
    IF signalName = "" THEN
        RETURN FALSE;
    ENDIF
    TEST slot
    CASE 1:
        AliasIO signalName, doSig1;
    CASE 2:
        AliasIO signalName, doSig2;
    CASE 3:
        AliasIO signalName, doSig3;
    CASE 4:
        AliasIO signalName, doSig4;
    CASE 5:
        AliasIO signalName, doSig5;
    CASE 6:
        AliasIO signalName, doSig6;
    CASE 7:
        AliasIO signalName, doSig7;
    CASE 8:
        AliasIO signalName, doSig8;
    DEFAULT:
        RETURN FALSE;
    ENDTEST
    RETURN TRUE;
ERROR
    TPWrite "SERVER: no digital output for index " + NumToStr(slot - 1, 0) + ":";
    TPWrite signalName;
    RETURN FALSE;
ENDFUNC

FUNC bool BindDi(num slot)
    VAR string signalName;

    signalName := diNames{slot};
    IF signalName = "" THEN
        RETURN FALSE;
    ENDIF
    TEST slot
    CASE 1:
        AliasIO signalName, diSig1;
    CASE 2:
        AliasIO signalName, diSig2;
    CASE 3:
        AliasIO signalName, diSig3;
    CASE 4:
        AliasIO signalName, diSig4;
    CASE 5:
        AliasIO signalName, diSig5;
    CASE 6:
        AliasIO signalName, diSig6;
    CASE 7:
        AliasIO signalName, diSig7;
    CASE 8:
        AliasIO signalName, diSig8;
    DEFAULT:
        RETURN FALSE;
    ENDTEST
    RETURN TRUE;
ERROR
    TPWrite "SERVER: no digital input for index " + NumToStr(slot - 1, 0) + ":";
    TPWrite signalName;
    RETURN FALSE;
ENDFUNC

! A protocol index (0..7, a whole number) whose signal is bound.
FUNC bool IoIndexOk(num index, bool isOutput)
    IF index < 0 OR index > MAX_IO - 1 THEN
        ! REFUSE: io-index-range - an index outside 0 .. MAX_IO - 1
        RETURN FALSE;
    ENDIF
    IF index <> Round(index) THEN
        ! REFUSE: io-index-fraction - an index that is not a whole number
        RETURN FALSE;
    ENDIF
    IF isOutput THEN
        ! REFUSE: output-unbound - no output bound at this index (doNames, BindIoSignals)
        RETURN doBound{index + 1};
    ENDIF
    ! REFUSE: input-unbound - no input bound at this index (diNames, BindIoSignals)
    RETURN diBound{index + 1};
ENDFUNC

! Set the output of array slot 1..8 (protocol index + 1) to 0 or 1.
PROC SetDoSlot(num slot, num doValue)
    TEST slot
    CASE 1:
        SetDO doSig1, doValue;
    CASE 2:
        SetDO doSig2, doValue;
    CASE 3:
        SetDO doSig3, doValue;
    CASE 4:
        SetDO doSig4, doValue;
    CASE 5:
        SetDO doSig5, doValue;
    CASE 6:
        SetDO doSig6, doValue;
    CASE 7:
        SetDO doSig7, doValue;
    CASE 8:
        SetDO doSig8, doValue;
    ENDTEST
ENDPROC

! The value (0 or 1) of the input of array slot 1..8 (protocol index + 1).
FUNC num ReadDiSlot(num slot)
    TEST slot
    CASE 1:
        RETURN DInput(diSig1);
    CASE 2:
        RETURN DInput(diSig2);
    CASE 3:
        RETURN DInput(diSig3);
    CASE 4:
        RETURN DInput(diSig4);
    CASE 5:
        RETURN DInput(diSig5);
    CASE 6:
        RETURN DInput(diSig6);
    CASE 7:
        RETURN DInput(diSig7);
    CASE 8:
        RETURN DInput(diSig8);
    ENDTEST
    RETURN 0;
ENDFUNC

ENDMODULE
