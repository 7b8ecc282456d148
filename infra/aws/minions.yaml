AWSTemplateFormatVersion: "2010-09-09"
Description: >-
  minions on AWS: an ECS cluster with the FARGATE and FARGATE_SPOT capacity
  providers (and, optionally, a capacity provider of GPU instances for the
  learner), the task and execution roles, the functions' log group, a VPC
  whose security group opens only the gRPC port to the driver's address, and
  the ECR repository of the function image. Outputs are the values of the
  [backend.aws] table (infra/aws/README.md).

Parameters:
  DriverCidr:
    Type: String
    Description: >-
      The address the driver (`minions deploy`) calls the functions from, as a
      CIDR, e.g. 203.0.113.7/32 (curl -s https://checkip.amazonaws.com). Only
      this range may reach the functions' gRPC port.
    AllowedPattern: ^(\d{1,3}\.){3}\d{1,3}/\d{1,2}$
    ConstraintDescription: an IPv4 CIDR such as 203.0.113.7/32
  FunctionPort:
    Type: Number
    Default: 50051
    MinValue: 1
    MaxValue: 65535
    Description: The port the runtime listens on (backend.aws.port).
  VpcCidr:
    Type: String
    Default: 10.80.0.0/16
    AllowedPattern: ^(\d{1,3}\.){3}\d{1,3}/16$
    Description: A /16 for the functions' VPC; two /20 public subnets are cut from it.
  LogRetentionDays:
    Type: Number
    Default: 14
    AllowedValues: [1, 3, 5, 7, 14, 30, 60, 90, 120, 150, 180, 365]
    Description: Days the functions' logs are kept.
  PrivateSubnets:
    Type: String
    Default: none
    AllowedValues: [none, nat, endpoints]
    Description: >-
      Two private subnets too, for backend.aws.assign_public_ip = false (a driver inside
      the VPC): "nat" gives them a NAT gateway (in subnet A), "endpoints" VPC endpoints
      for ECR (api, dkr), S3 (gateway, image layers), CloudWatch Logs and Secrets
      Manager, so tasks pull their image with no public IP. A task with no public IP in
      the public subnets cannot pull it (no route out).
  RepositoryName:
    Type: String
    Default: minions
    AllowedPattern: ^[a-z0-9]+((\.|_|__|-+)[a-z0-9]+)*(/[a-z0-9]+((\.|_|__|-+)[a-z0-9]+)*)*$
    MinLength: 2
    MaxLength: 256
    ConstraintDescription: >-
      lowercase letters, digits and . _ - / (ECR's repositoryName pattern, botocore
      data/ecr/2015-09-21/service-2.json shape RepositoryName)
    Description: >-
      The ECR repository of the function image. ECR names are lowercase; the stack
      name may have capitals, so it is not used.
  GpuLearner:
    Type: String
    Default: "false"
    AllowedValues: ["true", "false"]
    Description: >-
      "true" adds an Auto Scaling group of GPU instances (from zero) and its
      ECS capacity provider, for backend.aws.learner = "gpu".
  GpuInstanceType:
    Type: String
    Default: g4dn.xlarge
    Description: GPU instance type of the learner's capacity (g4dn.xlarge has one T4).
  GpuMaxInstances:
    Type: Number
    Default: 1
    MinValue: 1
    MaxValue: 10
    Description: Most GPU instances the capacity provider may start.
  GpuAmi:
    Type: AWS::SSM::Parameter::Value<AWS::EC2::Image::Id>
    Default: /aws/service/ecs/optimized-ami/amazon-linux-2023/gpu/recommended/image_id
    Description: The ECS-optimized GPU AMI (resolved from SSM at deploy time).

Conditions:
  WithGpu: !Equals [!Ref GpuLearner, "true"]
  WithPrivate: !Not [!Equals [!Ref PrivateSubnets, none]]
  WithNat: !Equals [!Ref PrivateSubnets, nat]
  WithEndpoints: !Equals [!Ref PrivateSubnets, endpoints]

Resources:
  # ------------------------------------------------------------------ network
  Vpc:
    Type: AWS::EC2::VPC
    Properties:
      CidrBlock: !Ref VpcCidr
      EnableDnsHostnames: true
      EnableDnsSupport: true
      Tags: [{Key: Name, Value: !Sub "${AWS::StackName}-vpc"}, {Key: minions, Value: "true"}]

  FlowLogRole:
    Type: AWS::IAM::Role
    Properties:
      AssumeRolePolicyDocument:
        Version: "2012-10-17"
        Statement:
          - Effect: Allow
            Principal: {Service: vpc-flow-logs.amazonaws.com}
            Action: sts:AssumeRole
      Policies:
        - PolicyName: write-flow-logs
          PolicyDocument:
            Version: "2012-10-17"
            Statement:
              - Effect: Allow
                Action: [logs:CreateLogStream, logs:PutLogEvents, logs:DescribeLogStreams]
                Resource: !GetAtt FlowLogGroup.Arn

  FlowLogGroup:
    Type: AWS::Logs::LogGroup
    Metadata:
      checkov:
        skip:
          - id: CKV_AWS_158
            comment: Flow logs hold addresses and ports only; the account's default encryption applies.
    Properties:
      LogGroupName: !Sub "/minions/${AWS::StackName}/vpc-flow"
      RetentionInDays: !Ref LogRetentionDays

  FlowLog:
    Type: AWS::EC2::FlowLog
    Properties:
      ResourceId: !Ref Vpc
      ResourceType: VPC
      TrafficType: REJECT
      LogDestinationType: cloud-watch-logs
      LogGroupName: !Ref FlowLogGroup
      DeliverLogsPermissionArn: !GetAtt FlowLogRole.Arn

  InternetGateway:
    Type: AWS::EC2::InternetGateway

  GatewayAttachment:
    Type: AWS::EC2::VPCGatewayAttachment
    Properties:
      VpcId: !Ref Vpc
      InternetGatewayId: !Ref InternetGateway

  PublicRoutes:
    Type: AWS::EC2::RouteTable
    Properties:
      VpcId: !Ref Vpc

  DefaultRoute:
    Type: AWS::EC2::Route
    DependsOn: GatewayAttachment
    Properties:
      RouteTableId: !Ref PublicRoutes
      DestinationCidrBlock: 0.0.0.0/0
      GatewayId: !Ref InternetGateway

  # Tasks get a public IP from RunTask (assignPublicIp), not from the subnet.
  SubnetA:
    Type: AWS::EC2::Subnet
    Properties:
      VpcId: !Ref Vpc
      CidrBlock: !Select [0, !Cidr [!Ref VpcCidr, 2, 12]]
      AvailabilityZone: !Select [0, !GetAZs ""]
      MapPublicIpOnLaunch: false
      Tags: [{Key: Name, Value: !Sub "${AWS::StackName}-a"}]

  SubnetB:
    Type: AWS::EC2::Subnet
    Properties:
      VpcId: !Ref Vpc
      CidrBlock: !Select [1, !Cidr [!Ref VpcCidr, 2, 12]]
      AvailabilityZone: !Select [1, !GetAZs ""]
      MapPublicIpOnLaunch: false
      Tags: [{Key: Name, Value: !Sub "${AWS::StackName}-b"}]

  SubnetARoutes:
    Type: AWS::EC2::SubnetRouteTableAssociation
    Properties:
      SubnetId: !Ref SubnetA
      RouteTableId: !Ref PublicRoutes

  SubnetBRoutes:
    Type: AWS::EC2::SubnetRouteTableAssociation
    Properties:
      SubnetId: !Ref SubnetB
      RouteTableId: !Ref PublicRoutes

  # ------------------------------------------------------------------ private subnets (optional)
  # For assign_public_ip = false: a task without a public IP reaches ECR, S3 and CloudWatch
  # Logs through a NAT gateway or through VPC endpoints
  # (https://docs.aws.amazon.com/AmazonECR/latest/userguide/vpc-endpoints.html).
  PrivateSubnetA:
    Type: AWS::EC2::Subnet
    Condition: WithPrivate
    Properties:
      VpcId: !Ref Vpc
      CidrBlock: !Select [2, !Cidr [!Ref VpcCidr, 4, 12]]
      AvailabilityZone: !Select [0, !GetAZs ""]
      MapPublicIpOnLaunch: false
      Tags: [{Key: Name, Value: !Sub "${AWS::StackName}-private-a"}]

  PrivateSubnetB:
    Type: AWS::EC2::Subnet
    Condition: WithPrivate
    Properties:
      VpcId: !Ref Vpc
      CidrBlock: !Select [3, !Cidr [!Ref VpcCidr, 4, 12]]
      AvailabilityZone: !Select [1, !GetAZs ""]
      MapPublicIpOnLaunch: false
      Tags: [{Key: Name, Value: !Sub "${AWS::StackName}-private-b"}]

  PrivateRoutes:
    Type: AWS::EC2::RouteTable
    Condition: WithPrivate
    Properties:
      VpcId: !Ref Vpc

  PrivateSubnetARoutes:
    Type: AWS::EC2::SubnetRouteTableAssociation
    Condition: WithPrivate
    Properties:
      SubnetId: !Ref PrivateSubnetA
      RouteTableId: !Ref PrivateRoutes

  PrivateSubnetBRoutes:
    Type: AWS::EC2::SubnetRouteTableAssociation
    Condition: WithPrivate
    Properties:
      SubnetId: !Ref PrivateSubnetB
      RouteTableId: !Ref PrivateRoutes

  NatAddress:
    Type: AWS::EC2::EIP
    Condition: WithNat
    DependsOn: GatewayAttachment
    Properties:
      Domain: vpc

  NatGateway:
    Type: AWS::EC2::NatGateway
    Condition: WithNat
    Properties:
      AllocationId: !GetAtt NatAddress.AllocationId
      SubnetId: !Ref SubnetA

  PrivateDefaultRoute:
    Type: AWS::EC2::Route
    Condition: WithNat
    Properties:
      RouteTableId: !Ref PrivateRoutes
      DestinationCidrBlock: 0.0.0.0/0
      NatGatewayId: !Ref NatGateway

  EndpointSecurityGroup:
    Type: AWS::EC2::SecurityGroup
    Condition: WithEndpoints
    Properties:
      GroupDescription: minions VPC endpoints - HTTPS from the VPC
      VpcId: !Ref Vpc
      SecurityGroupIngress:
        - Description: HTTPS from the tasks (ECR, CloudWatch Logs, Secrets Manager)
          IpProtocol: tcp
          FromPort: 443
          ToPort: 443
          CidrIp: !Ref VpcCidr
      SecurityGroupEgress:
        - Description: Nothing out (endpoints answer, they do not call)
          IpProtocol: "-1"
          CidrIp: 127.0.0.1/32

  S3Endpoint:
    Type: AWS::EC2::VPCEndpoint
    Condition: WithEndpoints
    Properties:
      VpcId: !Ref Vpc
      ServiceName: !Sub "com.amazonaws.${AWS::Region}.s3"
      VpcEndpointType: Gateway
      RouteTableIds: [!Ref PrivateRoutes]

  EcrApiEndpoint:
    Type: AWS::EC2::VPCEndpoint
    Condition: WithEndpoints
    Properties:
      VpcId: !Ref Vpc
      ServiceName: !Sub "com.amazonaws.${AWS::Region}.ecr.api"
      VpcEndpointType: Interface
      PrivateDnsEnabled: true
      SubnetIds: [!Ref PrivateSubnetA, !Ref PrivateSubnetB]
      SecurityGroupIds: [!Ref EndpointSecurityGroup]

  EcrDkrEndpoint:
    Type: AWS::EC2::VPCEndpoint
    Condition: WithEndpoints
    Properties:
      VpcId: !Ref Vpc
      ServiceName: !Sub "com.amazonaws.${AWS::Region}.ecr.dkr"
      VpcEndpointType: Interface
      PrivateDnsEnabled: true
      SubnetIds: [!Ref PrivateSubnetA, !Ref PrivateSubnetB]
      SecurityGroupIds: [!Ref EndpointSecurityGroup]

  LogsEndpoint:
    Type: AWS::EC2::VPCEndpoint
    Condition: WithEndpoints
    Properties:
      VpcId: !Ref Vpc
      ServiceName: !Sub "com.amazonaws.${AWS::Region}.logs"
      VpcEndpointType: Interface
      PrivateDnsEnabled: true
      SubnetIds: [!Ref PrivateSubnetA, !Ref PrivateSubnetB]
      SecurityGroupIds: [!Ref EndpointSecurityGroup]

  SecretsManagerEndpoint:
    Type: AWS::EC2::VPCEndpoint
    Condition: WithEndpoints
    Properties:
      VpcId: !Ref Vpc
      ServiceName: !Sub "com.amazonaws.${AWS::Region}.secretsmanager"
      VpcEndpointType: Interface
      PrivateDnsEnabled: true
      SubnetIds: [!Ref PrivateSubnetA, !Ref PrivateSubnetB]
      SecurityGroupIds: [!Ref EndpointSecurityGroup]

  FunctionSecurityGroup:
    Type: AWS::EC2::SecurityGroup
    Properties:
      GroupDescription: minions functions - the gRPC port from the driver only
      VpcId: !Ref Vpc
      SecurityGroupIngress:
        - Description: gRPC (TLS, run token) from the driver
          IpProtocol: tcp
          FromPort: !Ref FunctionPort
          ToPort: !Ref FunctionPort
          CidrIp: !Ref DriverCidr
      SecurityGroupEgress:
        - Description: HTTPS to ECR, S3 (image layers) and CloudWatch Logs
          IpProtocol: tcp
          FromPort: 443
          ToPort: 443
          CidrIp: 0.0.0.0/0

  # ------------------------------------------------------------------ image and logs
  Repository:
    Type: AWS::ECR::Repository
    Metadata:
      checkov:
        skip:
          - id: CKV_AWS_136
            comment: The image holds no secrets (the token and TLS key arrive at run time); AES-256 default encryption applies.
    Properties:
      RepositoryName: !Ref RepositoryName
      ImageTagMutability: IMMUTABLE
      ImageScanningConfiguration: {ScanOnPush: true}
      LifecyclePolicy:
        LifecyclePolicyText: >-
          {"rules": [{"rulePriority": 1, "description": "keep the last 10 images",
          "selection": {"tagStatus": "any", "countType": "imageCountMoreThan",
          "countNumber": 10}, "action": {"type": "expire"}}]}

  FunctionLogGroup:
    Type: AWS::Logs::LogGroup
    Metadata:
      checkov:
        skip:
          - id: CKV_AWS_158
            comment: The runtime never logs the run token or TLS key; the account's default encryption applies.
    Properties:
      LogGroupName: !Sub "/minions/${AWS::StackName}/functions"
      RetentionInDays: !Ref LogRetentionDays

  # ------------------------------------------------------------------ roles
  ExecutionRole:
    Type: AWS::IAM::Role
    Properties:
      Description: ECS pulls the function image, reads the run's secrets and writes its logs with this role.
      AssumeRolePolicyDocument:
        Version: "2012-10-17"
        Statement:
          - Effect: Allow
            Principal: {Service: ecs-tasks.amazonaws.com}
            Action: sts:AssumeRole
            Condition:
              StringEquals: {"aws:SourceAccount": !Ref "AWS::AccountId"}
      Policies:
        - PolicyName: pull-image-write-logs
          PolicyDocument:
            Version: "2012-10-17"
            Statement:
              - Effect: Allow
                Action: ecr:GetAuthorizationToken
                Resource: "*"
              - Effect: Allow
                Action: [ecr:BatchCheckLayerAvailability, ecr:GetDownloadUrlForLayer,
                         ecr:BatchGetImage]
                Resource: !GetAtt Repository.Arn
              - Effect: Allow
                Action: [logs:CreateLogStream, logs:PutLogEvents]
                Resource: !GetAtt FunctionLogGroup.Arn
        # ECS injects each task's token and TLS key from Secrets Manager with this role
        # ("Required IAM permissions for Amazon ECS secrets",
        # https://docs.aws.amazon.com/AmazonECS/latest/developerguide/secrets-envvar-secrets-manager.html):
        # only the secrets the backend makes, minions/<run_id>/*, and only those carrying its
        # run tag (secretsmanager:ResourceTag/<key>, https://docs.aws.amazon.com/secretsmanager/latest/userguide/reference_iam-permissions.html).
        # The default aws/secretsmanager key needs no kms:Decrypt here.
        - PolicyName: read-run-secrets
          PolicyDocument:
            Version: "2012-10-17"
            Statement:
              - Effect: Allow
                Action: secretsmanager:GetSecretValue
                Resource: !Sub "arn:${AWS::Partition}:secretsmanager:${AWS::Region}:${AWS::AccountId}:secret:minions/*"
                Condition:
                  "Null": {"secretsmanager:ResourceTag/minions:run": "false"}

  # What the driver (`minions deploy`, `doctor`, `gc`) may do, and nothing more: exactly the
  # calls of backends/aws/minions_aws (backends/aws/tests/test_aws_fidelity.py checks it),
  # plus iam:PassRole for the two roles and ecs:TagResource, which RunTask and
  # RegisterTaskDefinition need to pass roles and tags
  # (https://docs.aws.amazon.com/AmazonECS/latest/developerguide/supported-iam-actions-tagging.html).
  # sts:GetCallerIdentity needs no permission (botocore data/sts GetCallerIdentity).
  # Attach it to the driver's user or role.
  DriverPolicy:
    Type: AWS::IAM::ManagedPolicy
    Metadata:
      checkov:
        skip:
          - id: CKV_AWS_111
            comment: Only ecs:RegisterTaskDefinition is a write on "*"; it has no resource-level permission.
    Properties:
      Description: The calls of the minions AWS backend's driver, on this stack's resources.
      PolicyDocument:
        Version: "2012-10-17"
        Statement:
          - Sid: ReadOnlyWithoutResourceLevelPermissions
            Effect: Allow
            Action:
              - ec2:DescribeInstances
              - ec2:DescribeNetworkInterfaces
              - ec2:DescribeRouteTables
              - ec2:DescribeSecurityGroups
              - ec2:DescribeSubnets
              - ec2:DescribeVpcEndpoints
              - ecs:DescribeTaskDefinition
              - logs:DescribeLogGroups
              - secretsmanager:ListSecrets
              - servicequotas:GetAWSDefaultServiceQuota
              - servicequotas:GetServiceQuota
            Resource: "*"
          - Sid: TaskDefinitions
            Effect: Allow
            Action: ecs:RegisterTaskDefinition
            Resource: "*"
          - Sid: RunOnThisCluster
            Effect: Allow
            Action: ecs:RunTask
            Resource: !Sub "arn:${AWS::Partition}:ecs:${AWS::Region}:${AWS::AccountId}:task-definition/minions-*"
            Condition:
              ArnEquals: {"ecs:cluster": !GetAtt Cluster.Arn}
          - Sid: TasksOfThisCluster
            Effect: Allow
            Action: [ecs:DescribeTasks, ecs:StopTask]
            Resource: !Sub "arn:${AWS::Partition}:ecs:${AWS::Region}:${AWS::AccountId}:task/${Cluster}/*"
          - Sid: ListAndInstancesOfThisCluster
            Effect: Allow
            Action: [ecs:ListTasks, ecs:DescribeContainerInstances]
            Resource: !Sub "arn:${AWS::Partition}:ecs:${AWS::Region}:${AWS::AccountId}:container-instance/${Cluster}/*"
          - Sid: TheCluster
            Effect: Allow
            Action: ecs:DescribeClusters
            Resource: !GetAtt Cluster.Arn
          - Sid: TagOnCreate
            Effect: Allow
            Action: ecs:TagResource
            Resource:
              - !Sub "arn:${AWS::Partition}:ecs:${AWS::Region}:${AWS::AccountId}:task/${Cluster}/*"
              - !Sub "arn:${AWS::Partition}:ecs:${AWS::Region}:${AWS::AccountId}:task-definition/minions-*"
            Condition:
              StringEquals: {"ecs:CreateAction": [RunTask, RegisterTaskDefinition]}
          - Sid: TheTwoRoles
            Effect: Allow
            Action: [iam:GetRole, iam:PassRole]
            Resource: [!GetAtt ExecutionRole.Arn, !GetAtt TaskRole.Arn]
          - Sid: FunctionLogs
            Effect: Allow
            Action: logs:GetLogEvents
            Resource: !GetAtt FunctionLogGroup.Arn
          - Sid: FunctionImage
            Effect: Allow
            Action: ecr:DescribeImages
            Resource: !GetAtt Repository.Arn
          - Sid: RunSecrets
            Effect: Allow
            Action:
              - secretsmanager:CreateSecret
              - secretsmanager:DeleteSecret
              - secretsmanager:PutSecretValue
              - secretsmanager:TagResource
            Resource: !Sub "arn:${AWS::Partition}:secretsmanager:${AWS::Region}:${AWS::AccountId}:secret:minions/*"

  TaskRole:
    Type: AWS::IAM::Role
    Properties:
      Description: The functions run as this role; they call no AWS API, so it allows nothing.
      AssumeRolePolicyDocument:
        Version: "2012-10-17"
        Statement:
          - Effect: Allow
            Principal: {Service: ecs-tasks.amazonaws.com}
            Action: sts:AssumeRole
            Condition:
              StringEquals: {"aws:SourceAccount": !Ref "AWS::AccountId"}

  # ------------------------------------------------------------------ cluster
  Cluster:
    Type: AWS::ECS::Cluster
    Properties:
      ClusterName: !Sub "${AWS::StackName}"
      ClusterSettings:
        - Name: containerInsights
          Value: enabled
      Tags: [{Key: minions, Value: "true"}]

  ClusterCapacity:
    Type: AWS::ECS::ClusterCapacityProviderAssociations
    Properties:
      Cluster: !Ref Cluster
      CapacityProviders: !If
        - WithGpu
        - [FARGATE, FARGATE_SPOT, !Ref GpuCapacityProvider]
        - [FARGATE, FARGATE_SPOT]
      DefaultCapacityProviderStrategy:
        - CapacityProvider: FARGATE
          Weight: 1

  # ------------------------------------------------------------------ GPU learner (optional)
  GpuInstanceRole:
    Type: AWS::IAM::Role
    Condition: WithGpu
    Properties:
      Description: The GPU instances' ECS agent registers with the cluster with this role.
      AssumeRolePolicyDocument:
        Version: "2012-10-17"
        Statement:
          - Effect: Allow
            Principal: {Service: ec2.amazonaws.com}
            Action: sts:AssumeRole
      ManagedPolicyArns:
        - !Sub "arn:${AWS::Partition}:iam::aws:policy/service-role/AmazonEC2ContainerServiceforEC2Role"

  GpuInstanceProfile:
    Type: AWS::IAM::InstanceProfile
    Condition: WithGpu
    Properties:
      Roles: [!Ref GpuInstanceRole]

  # The GPU learner task uses the instance's network (awsvpc tasks on EC2 get no public
  # IP), so the instance carries the function security group and a public IP.
  GpuLaunchTemplate:
    Type: AWS::EC2::LaunchTemplate
    Condition: WithGpu
    Metadata:
      checkov:
        skip:
          - id: CKV_AWS_88
            comment: The driver calls the GPU learner at this address; the security group opens only the gRPC port to DriverCidr.
    Properties:
      LaunchTemplateData:
        ImageId: !Ref GpuAmi
        InstanceType: !Ref GpuInstanceType
        IamInstanceProfile: {Arn: !GetAtt GpuInstanceProfile.Arn}
        NetworkInterfaces:
          - DeviceIndex: 0
            AssociatePublicIpAddress: true
            Groups: [!Ref FunctionSecurityGroup]
        MetadataOptions: {HttpTokens: required, HttpEndpoint: enabled}
        Monitoring: {Enabled: true}
        BlockDeviceMappings:
          - DeviceName: /dev/xvda
            Ebs: {VolumeSize: 60, VolumeType: gp3, Encrypted: true}
        UserData:
          Fn::Base64: !Sub |
            #!/bin/bash
            echo ECS_CLUSTER=${Cluster} >> /etc/ecs/ecs.config
            echo ECS_ENABLE_GPU_SUPPORT=true >> /etc/ecs/ecs.config

  GpuGroup:
    Type: AWS::AutoScaling::AutoScalingGroup
    Condition: WithGpu
    Properties:
      MinSize: "0"
      MaxSize: !Ref GpuMaxInstances
      DesiredCapacity: "0"
      VPCZoneIdentifier: [!Ref SubnetA, !Ref SubnetB]
      LaunchTemplate:
        LaunchTemplateId: !Ref GpuLaunchTemplate
        Version: !GetAtt GpuLaunchTemplate.LatestVersionNumber
      NewInstancesProtectedFromScaleIn: false
      Tags:
        - {Key: minions, Value: "true", PropagateAtLaunch: true}

  GpuCapacityProvider:
    Type: AWS::ECS::CapacityProvider
    Condition: WithGpu
    Properties:
      AutoScalingGroupProvider:
        AutoScalingGroupArn: !Ref GpuGroup
        ManagedScaling:
          Status: ENABLED
          TargetCapacity: 100
          MinimumScalingStepSize: 1
          MaximumScalingStepSize: 1
        ManagedTerminationProtection: DISABLED

Outputs:
  Cluster:
    Description: backend.aws.cluster
    Value: !Ref Cluster
  Subnets:
    Description: backend.aws.subnets (comma-separated), with assign_public_ip = true
    Value: !Join [",", [!Ref SubnetA, !Ref SubnetB]]
  PrivateSubnets:
    Condition: WithPrivate
    Description: backend.aws.subnets (comma-separated), with assign_public_ip = false
    Value: !Join [",", [!Ref PrivateSubnetA, !Ref PrivateSubnetB]]
  SecurityGroup:
    Description: backend.aws.security_group
    Value: !Ref FunctionSecurityGroup
  ExecutionRoleArn:
    Description: backend.aws.execution_role_arn
    Value: !GetAtt ExecutionRole.Arn
  TaskRoleArn:
    Description: backend.aws.task_role_arn
    Value: !GetAtt TaskRole.Arn
  LogGroup:
    Description: backend.aws.log_group
    Value: !Ref FunctionLogGroup
  RepositoryUri:
    Description: Push the function image here; backend.aws.image is this URI with its tag.
    Value: !GetAtt Repository.RepositoryUri
  DriverPolicyArn:
    Description: Attach this managed policy to the driver's user or role.
    Value: !Ref DriverPolicy
  GpuCapacityProvider:
    Condition: WithGpu
    Description: backend.aws.gpu_capacity_provider (with learner = "gpu")
    Value: !Ref GpuCapacityProvider
